"""Scene folders: one RGB-D frame with an optional ``scene.json`` (as ``examples/render_scenes.py``
writes them) -- the examples, the studio's Scene tab and the tests read them here.

``scene.json`` (every key optional; a folder without one uses the conventional file names)::

    {"name": str, "description": str, "depth_scale": number > 0 (units per metre),
     "files": {"color", "depth", "intrinsics", "camera_pose", "mask": relative paths},
     "target": index into "objects",
     "objects": [{"mask_id": int >= 1, "target": bool, "key": str, "name": str, ...}],
     "tasks": [{"task": str, ...}], ...}

Without ``files`` the names are ``color.png``/``.jpg``, ``depth.png``/``.npy``,
``intrinsics.json``/``.npy`` (or ``K.npy``), optional ``camera_pose.npy`` and ``mask.png``.
The JSON is untrusted: its size, types and counts are checked and its paths must stay inside the
folder; every problem is a :class:`~grim.errors.LoadError` naming the file and the key.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from grim.errors import InputError, LoadError
from grim.io._files import PathLike, check_exists
from grim.io.rgbd import load_rgbd, rgbd_to_cloud
from grim.types import FeatureCloud, RGBDView

SCENE_JSON = "scene.json"
MAX_SCENE_JSON_BYTES = 1 << 20
"""``scene.json`` larger than this (1 MiB) is refused before it is parsed."""
MAX_OBJECTS = 64
MAX_TASKS = 64
MAX_TEXT = 2000
"""Longest accepted ``name`` / ``description`` / task text (characters)."""
FILE_KEYS: tuple[str, ...] = ("color", "depth", "intrinsics", "camera_pose", "mask")
_CONVENTIONAL: Mapping[str, tuple[str, ...]] = {
    "color": ("color.png", "color.jpg"),
    "depth": ("depth.png", "depth.npy"),
    "intrinsics": ("intrinsics.json", "intrinsics.npy", "K.npy"),
    "camera_pose": ("camera_pose.npy",),
    "mask": ("mask.png",),
}


@dataclass(frozen=True, eq=False)
class SceneFrame:
    """A scene folder, read.

    Attributes:
        folder: where it was read from.
        name: ``scene.json``'s ``name``, else the folder's name.
        description: ``scene.json``'s ``description`` (``""`` without one).
        meta: the parsed ``scene.json`` (``{}`` without one); the keys above are checked, the
            rest (poses, parts, provenance ...) is passed through unread.
        view: the RGB-D frame (``T_world_from_camera`` set when the folder has a camera pose).
        cloud: every valid depth pixel back-projected (world frame when posed), coloured.
        pixels: ``(N, 2)`` int64 ``(row, col)`` of each point of ``cloud``.
        mask: ``(H, W)`` integer instance mask (0 = background, ``k`` = object ``k``), or
            ``None`` when the folder has none.
        objects: ``scene.json``'s ``objects`` records.
        target_object: the target's record (``target`` index, else the first object marked
            ``"target": true``), or ``None``.
        target_indices: indices into ``cloud`` of the target's pixels, or ``None`` (no mask or
            no target).
        target: the target object's cloud (``rgbd_to_cloud`` on its mask), or ``None``.
        tasks: the suggested task texts, in ``scene.json``'s order.
    """

    folder: Path
    name: str
    description: str
    meta: Mapping[str, Any]
    view: RGBDView
    cloud: FeatureCloud
    pixels: np.ndarray
    mask: np.ndarray | None
    objects: tuple[Mapping[str, Any], ...]
    target_object: Mapping[str, Any] | None
    target_indices: np.ndarray | None
    target: FeatureCloud | None
    tasks: tuple[str, ...]


def _read_meta(path: Path) -> dict[str, Any]:
    try:
        size = path.stat().st_size
        if size > MAX_SCENE_JSON_BYTES:
            raise LoadError(
                f"{path}: {size} bytes; a scene.json may hold at most {MAX_SCENE_JSON_BYTES}"
            )
        meta = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise LoadError(f"{path}: not readable JSON ({exc})") from exc
    if not isinstance(meta, dict):
        raise LoadError(f"{path}: expected a JSON object, got {type(meta).__name__}")
    return meta


def _text(meta: Mapping[str, Any], key: str, where: str, default: str) -> str:
    val = meta.get(key, default)
    if not isinstance(val, str) or len(val) > MAX_TEXT:
        raise LoadError(f"{where}: {key!r} must be a string of at most {MAX_TEXT} characters")
    return val


def _records(meta: Mapping[str, Any], key: str, limit: int, where: str) -> list[dict[str, Any]]:
    val = meta.get(key, [])
    if not isinstance(val, list) or len(val) > limit:
        raise LoadError(f"{where}: {key!r} must be a list of at most {limit} objects")
    if not all(isinstance(v, dict) for v in val):
        raise LoadError(f"{where}: every item of {key!r} must be a JSON object")
    return val


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_objects(objects: list[dict[str, Any]], where: str) -> None:
    for i, o in enumerate(objects):
        mid = o.get("mask_id")
        if mid is not None and not (_is_int(mid) and 1 <= mid <= 65535):
            raise LoadError(f"{where}: objects[{i}].mask_id must be an integer in 1..65535")
        if not isinstance(o.get("target", False), bool):
            raise LoadError(f"{where}: objects[{i}].target must be true or false")
        for k in ("key", "name"):
            if k in o and not isinstance(o[k], str):
                raise LoadError(f"{where}: objects[{i}].{k} must be a string")


def _target(meta: Mapping[str, Any], objects: list[dict[str, Any]], where: str) -> dict | None:
    idx = meta.get("target")
    if idx is None:
        return next((o for o in objects if o.get("target")), None)
    if not _is_int(idx) or not 0 <= idx < len(objects):
        raise LoadError(f"{where}: 'target' must index 'objects' (0..{len(objects) - 1})")
    if objects[idx].get("target") is False:
        raise LoadError(f"{where}: 'target' is {idx} but objects[{idx}] says target: false")
    return objects[idx]


def _files(folder: Path, meta: Mapping[str, Any], where: str) -> dict[str, Path | None]:
    raw = meta.get("files", {})
    if not isinstance(raw, dict):
        raise LoadError(f"{where}: 'files' must be an object mapping {', '.join(FILE_KEYS)}")
    unknown = sorted(set(raw) - set(FILE_KEYS))
    if unknown:
        raise LoadError(
            f"{where}: unknown 'files' keys {unknown} (allowed: {', '.join(FILE_KEYS)})"
        )
    root = folder.resolve()
    out: dict[str, Path | None] = {}
    for key in FILE_KEYS:
        rel = raw.get(key)
        if rel is None:
            found = [folder / n for n in _CONVENTIONAL[key] if (folder / n).is_file()]
            out[key] = found[0] if found else None
            continue
        if not isinstance(rel, str) or not rel or Path(rel).is_absolute():
            raise LoadError(f"{where}: files.{key} must be a relative path, got {rel!r}")
        path = folder / rel
        if not path.resolve().is_relative_to(root):
            raise LoadError(f"{where}: files.{key} {rel!r} points outside the scene folder")
        check_exists(path, f"{where}: files.{key} ({path})")
        out[key] = path
    return out


def _depth_scale(meta: Mapping[str, Any], where: str) -> float:
    val = meta.get("depth_scale", 1000.0)
    if isinstance(val, bool) or not isinstance(val, int | float) or not math.isfinite(val):
        raise LoadError(f"{where}: 'depth_scale' must be a positive number, got {val!r}")
    if val <= 0:
        raise LoadError(f"{where}: 'depth_scale' must be a positive number, got {val!r}")
    return float(val)


def _read_mask(path: Path, shape: tuple[int, int]) -> np.ndarray:
    import cv2

    mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mask is None or mask.ndim != 2 or mask.dtype.kind not in "ui":
        raise LoadError(f"{path}: the mask must be a single-channel integer image")
    if mask.shape != shape:
        raise LoadError(
            f"{path}: mask is {mask.shape[::-1]} but the frame is {shape[::-1]} (W x H)"
        )
    return mask


def load_scene_folder(folder: PathLike) -> SceneFrame:
    """Read a scene folder (module docstring) into a :class:`SceneFrame`.

    Raises:
        LoadError: the folder or a file is missing or unreadable, ``scene.json`` is malformed
            (its message names the key), or a path in it leaves the folder.
    """
    root = Path(folder)
    if not root.is_dir():
        raise LoadError(f"{root}: not a scene folder")
    meta_path = root / SCENE_JSON
    meta = _read_meta(meta_path) if meta_path.is_file() else {}
    where = str(meta_path)
    files = _files(root, meta, where)
    if files["color"] is None or files["depth"] is None or files["intrinsics"] is None:
        raise LoadError(
            f"{root}: not an RGB-D frame folder (needs scene.json, or color.png + depth.png/.npy "
            "+ intrinsics.json/.npy)"
        )
    objects = _records(meta, "objects", MAX_OBJECTS, where)
    _check_objects(objects, where)
    target_object = _target(meta, objects, where)
    tasks = _records(meta, "tasks", MAX_TASKS, where)
    if not all(isinstance(t.get("task"), str) and len(t["task"]) <= MAX_TEXT for t in tasks):
        raise LoadError(f"{where}: every item of 'tasks' needs a 'task' string")
    try:
        view = load_rgbd(
            files["color"],
            files["depth"],
            files["intrinsics"],
            depth_scale=_depth_scale(meta, where),
            pose=files["camera_pose"],
        )
        cloud, pixels = rgbd_to_cloud(view)
    except InputError as exc:
        raise LoadError(f"{root}: {exc}") from exc
    mask = None if files["mask"] is None else _read_mask(files["mask"], view.shape)
    target_indices, target = None, None
    target_id = None if target_object is None else target_object.get("mask_id")
    if mask is not None and target_id is not None:
        target_indices = np.flatnonzero(mask[pixels[:, 0], pixels[:, 1]] == target_id)
        try:
            target, _ = rgbd_to_cloud(view, mask=mask == target_id)
        except InputError as exc:
            raise LoadError(f"{root}: the target (mask id {target_id}): {exc}") from exc
    return SceneFrame(
        folder=root,
        name=_text(meta, "name", where, root.name) or root.name,
        description=_text(meta, "description", where, ""),
        meta=meta,
        view=view,
        cloud=cloud,
        pixels=pixels,
        mask=mask,
        objects=tuple(objects),
        target_object=target_object,
        target_indices=target_indices,
        target=target,
        tasks=tuple(t["task"] for t in tasks),
    )
