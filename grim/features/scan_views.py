"""The RGB-D views of a TaskGrasp-layout scan folder, with their camera poses recovered.

TaskGrasp stores, per view ``i``, the colour and depth images, ``K`` and the segmented object
cloud ``{i}_pc.npy`` in the view's own "world" frame -- but not the camera pose. The files are
read by :func:`grim.io.load_taskgrasp_views`; here each pose is recovered with
:func:`~grim.features.lifting.recover_camera_pose` and expressed either in the view's own frame
or, through ``{i}_to_fused.npy``, in the scan's fused frame (the frame of ``fused_pc*.npy``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from grim._validate import readonly
from grim.errors import InputError, LoadError
from grim.features.lifting import recover_camera_pose
from grim.io.taskgrasp import load_taskgrasp_views
from grim.types import FeatureCloud, RGBDView

__all__ = ["ScanView", "load_scan_views"]


@dataclass(frozen=True, eq=False)
class ScanView:
    """One view of a scan folder, posed.

    Attributes:
        index: the view number ``i``.
        view: the RGB-D view with ``T_world_from_camera`` in the frame asked for (``"fused"``
            or the view's own frame).
        cloud: the view's segmented cloud (``{i}_pc.npy``) in its own frame.
        T_fused_from_view: ``(4, 4)`` from ``{i}_to_fused.npy``, or ``None``.
        T_view_from_camera: ``(4, 4)`` the recovered camera pose in the view's own frame.
        fitness: share of ``cloud`` points within 3 mm of the back-projected depth after
            registration.
        rmse: RMS distance of those points, metres.
    """

    index: int
    view: RGBDView
    cloud: FeatureCloud
    T_fused_from_view: np.ndarray | None
    T_view_from_camera: np.ndarray
    fitness: float
    rmse: float

    def __post_init__(self) -> None:
        for name in ("T_fused_from_view", "T_view_from_camera"):
            val = getattr(self, name)
            if val is not None:
                object.__setattr__(self, name, readonly(np.asarray(val, dtype=np.float64)))


def load_scan_views(
    folder: Path | str,
    *,
    frame: Literal["fused", "view"] = "fused",
    indices: list[int] | None = None,
) -> list[ScanView]:
    """Read the views of a TaskGrasp-layout scan folder and recover their camera poses.

    ``frame="fused"`` poses every view in the fused frame (needs each ``{i}_to_fused.npy``);
    ``frame="view"`` poses each in its own frame. ``indices`` picks views (default: all).
    Raises :class:`LoadError` for missing or malformed files and
    :class:`~grim.errors.PipelineError` when a pose cannot be recovered.
    """
    if frame not in ("fused", "view"):
        raise InputError(f"frame: {frame!r} is not one of fused, view")
    raw = load_taskgrasp_views(folder)
    if not raw:
        raise LoadError(f"{folder}: no views ({{i}}_color.png) in this folder")
    found = [v.index for v in raw]
    if indices is not None:
        missing = sorted(set(indices) - set(found))
        if missing:
            raise LoadError(f"{folder}: no view(s) {missing}; views here: {found}")
        raw = [v for v in raw if v.index in set(indices)]
    out: list[ScanView] = []
    for tv in raw:
        if frame == "fused" and tv.T_fused_from_view is None:
            raise LoadError(
                f"{Path(folder) / f'{tv.index}_to_fused.npy'}: missing, so view {tv.index} "
                "cannot be posed in the fused frame (use frame='view')"
            )
        T_view_from_camera, fitness, rmse = recover_camera_pose(tv.view, tv.cloud)
        if frame == "fused":
            assert tv.T_fused_from_view is not None
            T_world = np.asarray(tv.T_fused_from_view) @ T_view_from_camera
        else:
            T_world = T_view_from_camera
        view = dataclasses.replace(tv.view, T_world_from_camera=T_world)
        out.append(
            ScanView(
                index=tv.index,
                view=view,
                cloud=tv.cloud,
                T_fused_from_view=tv.T_fused_from_view,
                T_view_from_camera=T_view_from_camera,
                fitness=float(fitness),
                rmse=float(rmse),
            )
        )
    return out
