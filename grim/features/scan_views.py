"""RGB-D views stored in the TaskGrasp scan layout, with their camera poses recovered.

A TaskGrasp scan folder holds, per view ``i``: ``{i}_color.png`` (RGB), ``{i}_depth.npy``
(uint16 millimetres; float arrays are taken as metres), ``{i}_camerainfo.npy`` (3x3 ``K``) and
``{i}_pc.npy`` (the segmented object cloud of that view, ``(N, 6)`` xyz + rgb, in the view's own
"world" frame). The camera poses are not stored: :func:`load_scan_views` recovers each one with
:func:`~grim.features.lifting.recover_camera_pose`. When ``{i}_to_fused.npy`` (4x4) is present
the view can also be posed in the fused frame (``fused_pc*.npy``); a ``{i}_camera_pose.npy``
(4x4 camera-to-world, as in GraspGPT's RealSense captures) is used as is.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from grim._validate import as_array, readonly
from grim.errors import InputError, LoadError
from grim.features.lifting import recover_camera_pose
from grim.io.clouds import load_cloud
from grim.io.rgbd import load_rgbd
from grim.types import FeatureCloud, RGBDView

__all__ = ["ScanView", "load_scan_views", "scan_view_indices"]

_COLOR = re.compile(r"(\d+)_color\.png")


@dataclass(frozen=True, eq=False)
class ScanView:
    """One view of a scan folder.

    Attributes:
        index: the view number ``i``.
        view: the RGB-D view; its ``T_world_from_camera`` is in the frame asked for
            (``"fused"`` or the view's own frame).
        cloud: the segmented cloud of the view (``{i}_pc.npy``) in its own frame, or ``None``.
        T_fused_from_view: ``(4, 4)`` from ``{i}_to_fused.npy``, or ``None``.
        fitness: share of ``cloud`` points within 3 mm of the depth after pose recovery
            (``nan`` when the pose was read from a file).
        rmse: RMS distance of those points, metres (``nan`` likewise).
    """

    index: int
    view: RGBDView
    cloud: FeatureCloud | None
    T_fused_from_view: np.ndarray | None
    fitness: float
    rmse: float

    def __post_init__(self) -> None:
        if self.T_fused_from_view is not None:
            object.__setattr__(
                self, "T_fused_from_view", readonly(np.asarray(self.T_fused_from_view))
            )


def scan_view_indices(folder: Path | str) -> list[int]:
    """The view numbers ``i`` with an ``{i}_color.png`` in ``folder``, sorted."""
    root = Path(folder)
    if not root.is_dir():
        raise LoadError(f"{root}: not a folder")
    out = [int(m.group(1)) for p in root.iterdir() if (m := _COLOR.fullmatch(p.name))]
    return sorted(out)


def _load_npy(path: Path) -> np.ndarray:
    if not path.is_file():
        raise LoadError(f"{path}: missing")
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise LoadError(f"{path}: not a readable .npy array ({exc})") from exc


def _load_transform(path: Path) -> np.ndarray:
    try:
        return as_array(_load_npy(path), str(path), shape=(4, 4))
    except InputError as exc:
        raise LoadError(str(exc)) from exc


def load_scan_views(
    folder: Path | str,
    *,
    frame: Literal["fused", "view"] = "fused",
    indices: list[int] | None = None,
) -> list[ScanView]:
    """Read the views of a TaskGrasp-layout scan folder and pose them.

    ``frame="fused"`` poses each view in the scan's fused frame (needs ``{i}_to_fused.npy``
    for every view recovered from its cloud); ``frame="view"`` in each view's own frame (where
    its ``{i}_pc.npy`` lives). Raises :class:`LoadError` for missing or malformed files and
    :class:`~grim.errors.PipelineError` when a pose cannot be recovered.
    """
    if frame not in ("fused", "view"):
        raise InputError(f"frame: {frame!r} is not one of fused, view")
    root = Path(folder)
    found = scan_view_indices(root)
    if not found:
        raise LoadError(f"{root}: no views ({{i}}_color.png) in this folder")
    chosen = found if indices is None else list(indices)
    missing = sorted(set(chosen) - set(found))
    if missing:
        raise LoadError(f"{root}: no view(s) {missing}; views here: {found}")
    out: list[ScanView] = []
    for i in chosen:
        name = str(i)
        bare = load_rgbd(
            root / f"{i}_color.png",
            root / f"{i}_depth.npy",
            root / f"{i}_camerainfo.npy",
            depth_scale=1000.0,
            name=name,
        )
        to_fused_path = root / f"{i}_to_fused.npy"
        T_fused = _load_transform(to_fused_path) if to_fused_path.is_file() else None
        pose_path = root / f"{i}_camera_pose.npy"
        pc_path = root / f"{i}_pc.npy"
        cloud = load_cloud(pc_path) if pc_path.is_file() else None
        if pose_path.is_file():
            T_view_from_camera = _load_transform(pose_path)
            fitness = rmse = float("nan")
        elif cloud is not None:
            T_view_from_camera, fitness, rmse = recover_camera_pose(bare, cloud)
        else:
            raise LoadError(
                f"{root}: view {i} has neither {pose_path.name} nor {pc_path.name}, so its "
                "camera pose is unknown"
            )
        if frame == "fused":
            if T_fused is None and pose_path.is_file():
                T_world = T_view_from_camera  # a stored pose is already in the scan's world frame
            elif T_fused is None:
                raise LoadError(
                    f"{to_fused_path}: missing, so view {i} cannot be posed in the fused frame "
                    "(use the view's own frame instead)"
                )
            else:
                T_world = T_fused @ T_view_from_camera
        else:
            T_world = T_view_from_camera
        view = dataclasses.replace(bare, T_world_from_camera=T_world)
        out.append(ScanView(i, view, cloud, T_fused, float(fitness), float(rmse)))
    return out
