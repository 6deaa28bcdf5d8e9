"""Reading hand keypoints (21 x 3, metres) for :func:`grim.hand.hand_keypoints_to_grasp`.

Accepted files:

* ``.npy`` -- a numeric array ``(21, 3)`` or ``(1, 21, 3)`` (never a pickle);
* ``.json`` -- a list of 21 ``[x, y, z]`` lists, or of 21 ``{"x": .., "y": .., "z": ..}``
  objects (MediaPipe's world landmarks; other keys are ignored), optionally under a
  ``"keypoints"`` or ``"landmarks"`` key;
* ``.txt`` / ``.csv`` -- 21 rows of 3 numbers (whitespace / comma separated, ``#`` comments).

The order is MediaPipe / OpenPose's (see :mod:`grim.hand`).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from grim.errors import LoadError
from grim.hand import N_KEYPOINTS
from grim.io._files import PathLike, check_exists, check_numeric, label_of, load_npy

HAND_KEYPOINT_SUFFIXES: tuple[str, ...] = (".npy", ".json", ".txt", ".csv")


def _from_json(doc: Any, label: str) -> np.ndarray:
    if isinstance(doc, dict):
        for key in ("keypoints", "landmarks"):
            if key in doc:
                doc = doc[key]
                break
        else:
            raise LoadError(f"{label}: a JSON object needs a 'keypoints' or 'landmarks' list")
    if not isinstance(doc, list):
        raise LoadError(f"{label}: expected a JSON list of {N_KEYPOINTS} keypoints")
    rows = []
    for k, item in enumerate(doc):
        if isinstance(item, dict):
            missing = [c for c in "xyz" if c not in item]
            if missing:
                raise LoadError(f"{label}: keypoint {k} lacks {missing[0]!r}")
            item = [item["x"], item["y"], item["z"]]
        rows.append(item)
    try:
        return np.asarray(rows, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise LoadError(f"{label}: keypoints must be lists of 3 numbers") from exc


def load_hand_keypoints(path: PathLike, *, name: str | None = None) -> np.ndarray:
    """``(21, 3)`` float64 hand keypoints from ``path`` (formats in the module doc).

    ``name`` is how messages call the file (e.g. an upload's name). Raises
    :class:`LoadError`, naming the file, when it is missing, unreadable, of an unknown type,
    or does not hold 21 finite 3-D points.
    """
    p = Path(path)
    label = label_of(p, name)
    suffix = p.suffix.lower()
    if suffix not in HAND_KEYPOINT_SUFFIXES:
        raise LoadError(
            f"{label}: unknown hand keypoint file type {suffix!r}; use one of "
            + ", ".join(HAND_KEYPOINT_SUFFIXES)
        )
    if suffix == ".npy":
        arr = load_npy(p, label)
    else:
        check_exists(p, label)
        try:
            if suffix == ".json":
                arr = _from_json(json.loads(p.read_text(encoding="utf-8")), label)
            else:
                arr = np.loadtxt(p, delimiter="," if suffix == ".csv" else None, ndmin=2)
        except LoadError:
            raise
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            # Never quote the file's text: say where, not what.
            where = re.search(r"row (\d+)", str(exc)) if isinstance(exc, ValueError) else None
            at = f" (a value that is not a number in data row {int(where[1]) + 1})" if where else ""
            raise LoadError(f"{label}: cannot read hand keypoints{at}") from exc
    check_numeric(arr, label, "hand keypoints")
    if arr.shape == (1, N_KEYPOINTS, 3):
        arr = arr[0]
    if arr.shape != (N_KEYPOINTS, 3):
        raise LoadError(
            f"{label}: expected {N_KEYPOINTS} keypoints x 3 (x, y, z), got shape {arr.shape}"
        )
    return arr.astype(np.float64)


__all__ = ["HAND_KEYPOINT_SUFFIXES", "load_hand_keypoints"]
