"""Scene folders: one RGB-D frame of a scene -- the examples, the studio's Scene tab, the CLI and
the tests read them here, in one of two layouts.

**Scene layout** (``layout == "scene"``): one frame with an optional ``scene.json`` (as
``examples/render_scenes.py`` writes them). ``scene.json`` (every key optional; a folder without
one uses the conventional file names)::

    {"name": str, "description": str, "depth_scale": number > 0 (units per metre),
     "files": {"color", "depth", "intrinsics", "camera_pose", "mask": relative paths},
     "target": index into "objects",
     "objects": [{"mask_id": int >= 1, "target": bool, "key": str, "name": str, ...}],
     "tasks": [{"task": str, ...}], ...}

Without ``files`` the names are ``color.png``/``.jpg``, ``depth.png``/``.npy``,
``intrinsics.json``/``.yaml``/``.npy`` (or ``K.npy``), optional ``camera_pose.npy`` and
``mask.png``.

**Indexed layout** (``layout == "indexed"``): views ``i`` found by ``{i}_color.png``, each with
``{i}_depth.npy`` (or ``.png``; uint16 millimetres), intrinsics ``{i}_camerainfo.npy`` (3x3 K, as
in a TaskGrasp scan folder) or -- a RealSense capture stores none -- the ``intrinsics`` argument
or an ``intrinsics.json``/``.yaml``/``.npy``/``K.npy`` beside them (any form
:func:`grim.io.load_intrinsics` reads), and an optional ``{i}_camera_pose.npy``
(camera-to-world). ``view`` picks ``i`` (default: the lowest). Other files (``{i}_pc.npy``,
``{i}_to_fused.npy``, ...) are not read. No mask, no ``scene.json``.

Without a camera pose the camera frame is the world: the camera sits at the origin
(:attr:`SceneFrame.viewpoint`). An ``intrinsics`` argument overrides the folder's file.

Everything is untrusted: ``scene.json``'s size, types and counts are checked, every file read
must lie inside the folder (symbolic links included), image sizes are checked from the file
headers before decoding; every problem is a :class:`~grim.errors.LoadError` naming the file (and
the key).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from grim.errors import InputError, LoadError
from grim.io._files import PathLike, check_exists
from grim.io.rgbd import image_shape, load_rgbd, rgbd_to_cloud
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
    "intrinsics": ("intrinsics.json", "intrinsics.yaml", "intrinsics.npy", "K.npy"),
    "camera_pose": ("camera_pose.npy",),
    "mask": ("mask.png",),
}
_VIEW_RE = re.compile(r"^(\d{1,6})_color\.png$")
MAX_VIEWS = 10_000
"""An indexed folder with more ``{i}_color.png`` files than this is refused."""

Layout = Literal["scene", "indexed"]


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
        layout: ``"scene"`` or ``"indexed"`` (module docstring).
        view_index: the view ``i`` read from an indexed folder (``None`` for a scene folder).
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
    layout: Layout = "scene"
    view_index: int | None = None

    @property
    def viewpoint(self) -> np.ndarray:
        """``(3,)`` the camera centre in the cloud's (world) frame: the origin when the folder
        has no camera pose (the camera frame is then the world)."""
        T = self.view.T_world_from_camera
        return np.zeros(3) if T is None else np.array(T[:3, 3], dtype=np.float64)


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


def _inside(root: Path, path: Path, what: str) -> Path:
    """``path`` when it (links resolved) lies inside the folder ``root``, else a LoadError."""
    if not path.resolve().is_relative_to(root.resolve()):
        raise LoadError(f"{what} points outside the scene folder {root}")
    return path


def _files(folder: Path, meta: Mapping[str, Any], where: str) -> dict[str, Path | None]:
    raw = meta.get("files", {})
    if not isinstance(raw, dict):
        raise LoadError(f"{where}: 'files' must be an object mapping {', '.join(FILE_KEYS)}")
    unknown = sorted(set(raw) - set(FILE_KEYS))
    if unknown:
        raise LoadError(
            f"{where}: unknown 'files' keys {unknown} (allowed: {', '.join(FILE_KEYS)})"
        )
    out: dict[str, Path | None] = {}
    for key in FILE_KEYS:
        rel = raw.get(key)
        if rel is None:
            found = [folder / n for n in _CONVENTIONAL[key] if (folder / n).is_file()]
            out[key] = _inside(folder, found[0], f"{folder}: {key}") if found else None
            continue
        if not isinstance(rel, str) or not rel or Path(rel).is_absolute():
            got = "an absolute path" if isinstance(rel, str) and rel else _kind_of(rel)
            raise LoadError(f"{where}: files.{key} must be a relative path, got {got}")
        path = _inside(folder, folder / rel, f"{where}: files.{key}")
        check_exists(path, f"{where}: files.{key} ({path})")
        out[key] = path
    return out


def _depth_scale(meta: Mapping[str, Any], where: str) -> float:
    val = meta.get("depth_scale", 1000.0)
    if isinstance(val, bool) or not isinstance(val, int | float) or not math.isfinite(val):
        raise LoadError(f"{where}: 'depth_scale' must be a positive number, got {_kind_of(val)}")
    if val <= 0:
        raise LoadError(f"{where}: 'depth_scale' must be a positive number, got {val:g}")
    return float(val)


def _kind_of(val: object) -> str:
    """What a bad JSON value is, without quoting it (a scene file's text is not echoed)."""
    if val is None:
        return "null"
    if isinstance(val, bool):
        return "true/false"
    if isinstance(val, int | float):
        return "a non-finite number" if not math.isfinite(val) else f"{val:g}"
    if isinstance(val, str):
        return "an empty string" if not val else f"a string of {len(val)} characters"
    return f"a JSON {'list' if isinstance(val, list) else 'object'}"


def _read_mask(path: Path, shape: tuple[int, int]) -> np.ndarray:
    import cv2

    size = image_shape(path)[:2]
    if size != shape:
        raise LoadError(f"{path}: mask is {size[::-1]} but the frame is {shape[::-1]} (W x H)")
    mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mask is None or mask.ndim != 2 or mask.dtype.kind not in "ui":
        raise LoadError(f"{path}: the mask must be a single-channel integer image")
    return mask


IntrinsicsArg = np.ndarray | PathLike | None


def _frame(
    root: Path,
    color: Path,
    depth: Path,
    intrinsics: np.ndarray | PathLike,
    *,
    depth_scale: float,
    pose: Path | None,
    name: str,
) -> tuple[RGBDView, FeatureCloud, np.ndarray]:
    """The view, its back-projected cloud and the pixels of the cloud's points."""
    try:
        view = load_rgbd(color, depth, intrinsics, depth_scale=depth_scale, pose=pose, name=name)
        cloud, pixels = rgbd_to_cloud(view)
    except InputError as exc:
        raise LoadError(f"{root}: {exc}") from exc
    return view, cloud, pixels


def _no_intrinsics(root: Path, expected: str) -> LoadError:
    return LoadError(
        f"{root}: no camera intrinsics (no {expected}); pass them (a 3x3 K .npy, a JSON "
        "with fx, fy, cx, cy or K, an open3d intrinsics JSON, or a ROS CameraInfo JSON/YAML; "
        "the CLI's --intrinsics)"
    )


def _load_scene_layout(root: Path, intrinsics: IntrinsicsArg) -> SceneFrame:
    meta_path = root / SCENE_JSON
    meta = _read_meta(meta_path) if meta_path.is_file() else {}
    where = str(meta_path)
    files = _files(root, meta, where)
    if files["color"] is None or files["depth"] is None:
        raise LoadError(
            f"{root}: not an RGB-D frame folder (needs scene.json, or color.png + depth.png/.npy "
            "+ intrinsics.json/.npy, or {i}_color.png + {i}_depth.npy views)"
        )
    K = intrinsics if intrinsics is not None else files["intrinsics"]
    if K is None:
        raise _no_intrinsics(root, "intrinsics.json / .yaml / .npy or K.npy")
    objects = _records(meta, "objects", MAX_OBJECTS, where)
    _check_objects(objects, where)
    target_object = _target(meta, objects, where)
    tasks = _records(meta, "tasks", MAX_TASKS, where)
    if not all(isinstance(t.get("task"), str) and len(t["task"]) <= MAX_TEXT for t in tasks):
        raise LoadError(f"{where}: every item of 'tasks' needs a 'task' string")
    name = _text(meta, "name", where, root.name) or root.name
    description = _text(meta, "description", where, "")
    view, cloud, pixels = _frame(
        root,
        files["color"],
        files["depth"],
        K,
        depth_scale=_depth_scale(meta, where),
        pose=files["camera_pose"],
        name="",
    )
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
        name=name,
        description=description,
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


def view_indices(folder: PathLike) -> list[int]:
    """The views ``i`` of an indexed folder (its ``{i}_color.png`` files), ascending; ``[]``
    for any other folder."""
    root = Path(folder)
    if not root.is_dir():
        return []
    found = []
    for p in root.iterdir():
        m = _VIEW_RE.match(p.name)
        if m:
            found.append(int(m.group(1)))
            if len(found) > MAX_VIEWS:
                raise LoadError(f"{root}: more than {MAX_VIEWS} views ({{i}}_color.png files)")
    return sorted(found)


def _pick_view(root: Path, indices: list[int], view: int | None) -> int:
    if view is None:
        return indices[0]
    if isinstance(view, bool) or not isinstance(view, int | np.integer):
        raise InputError(f"view: expected a view number, got {view!r}")
    if int(view) not in indices:
        shown = ", ".join(str(i) for i in indices[:20]) + (" ..." if len(indices) > 20 else "")
        raise LoadError(f"{root}: no view {view} (it has views {shown})")
    return int(view)


def _indexed_file(root: Path, i: int, names: tuple[str, ...]) -> Path | None:
    for n in names:
        path = root / n.format(i=i)
        if path.is_file():
            return _inside(root, path, str(root))
    return None


def _load_indexed_layout(
    root: Path, indices: list[int], view: int | None, intrinsics: IntrinsicsArg
) -> SceneFrame:
    i = _pick_view(root, indices, view)
    color = _inside(root, root / f"{i}_color.png", str(root))
    depth = _indexed_file(root, i, ("{i}_depth.npy", "{i}_depth.png"))
    if depth is None:
        raise LoadError(f"{root}: view {i} has {i}_color.png but no {i}_depth.npy / .png")
    K = intrinsics
    if K is None:
        K = _indexed_file(root, i, ("{i}_camerainfo.npy", *_CONVENTIONAL["intrinsics"]))
    if K is None:
        raise _no_intrinsics(root, f"{i}_camerainfo.npy, intrinsics.json / .yaml / .npy or K.npy")
    pose = _indexed_file(root, i, ("{i}_camera_pose.npy",))
    frame_view, cloud, pixels = _frame(
        root, color, depth, K, depth_scale=1000.0, pose=pose, name=f"{root.name}/{i}"
    )
    return SceneFrame(
        folder=root,
        name=f"{root.name}/{i}",
        description="",
        meta={},
        view=frame_view,
        cloud=cloud,
        pixels=pixels,
        mask=None,
        objects=(),
        target_object=None,
        target_indices=None,
        target=None,
        tasks=(),
        layout="indexed",
        view_index=i,
    )


def load_scene_folder(
    folder: PathLike, *, view: int | None = None, intrinsics: IntrinsicsArg = None
) -> SceneFrame:
    """Read a scene folder of either layout (module docstring) into a :class:`SceneFrame`.

    Args:
        folder: the folder.
        view: the view ``i`` of an indexed folder (default: the lowest); a scene folder holds
            one frame, so it takes none.
        intrinsics: a ``(3, 3)`` K, ``(fx, fy, cx, cy)``, or a ``.npy`` / ``.json`` / ``.yaml`` path
            (:func:`grim.io.load_intrinsics`); overrides the folder's own.

    Raises:
        LoadError: the folder or a file is missing or unreadable, no intrinsics are known,
            ``scene.json`` is malformed (its message names the key), a path leaves the folder,
            colour, depth and mask differ in size. InputError: ``view`` for a scene folder.
    """
    root = Path(folder)
    if not root.is_dir():
        raise LoadError(f"{root}: not a scene folder")
    scene_names = (SCENE_JSON, *_CONVENTIONAL["color"])
    indices = [] if any((root / n).is_file() for n in scene_names) else view_indices(root)
    if indices:
        return _load_indexed_layout(root, indices, view, intrinsics)
    if view is not None:
        raise InputError(
            f"view {view}: {root} holds one frame (scene layout); a view number picks among "
            "the {i}_color.png views of an indexed folder"
        )
    return _load_scene_layout(root, intrinsics)
