"""The official TaskGrasp scan layout (Murali et al., CoRL 2020), one folder per object::

    scans/<object_id>/
        fused_pc_clean.npy          (N, 6) xyz (m) + rgb (0-255), the "fused" frame
        grasps/<id>/grasp.npy       (4, 4) annotated grasps, TaskGrasp convention, in the
                                    object-centred frame (fused frame minus the cloud's mean)
        {i}_color.png               per view i: RGB image
        {i}_depth.npy               (H, W) uint16 millimetres
        {i}_camerainfo.npy          (3, 3) K
        {i}_pc.npy                  (M, 6) the view's segmented cloud, in the view's OWN frame
        {i}_to_fused.npy            (optional, 4x4) T_fused_from_view

The per-view clouds are not in the fused frame (the object was moved between captures) and the
camera poses are not stored, so views come back with ``T_world_from_camera = None``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from grim._validate import readonly
from grim.errors import LoadError
from grim.geometry import check_rigid_transform
from grim.io._files import PathLike, as_load_error, check_numeric, load_npy
from grim.io.clouds import cloud_from_array, load_cloud
from grim.io.grasps import load_grasps
from grim.io.rgbd import load_rgbd
from grim.types import FeatureCloud, GraspSet, RGBDView

_VIEW_RE = re.compile(r"^(\d+)_color\.png$")


@dataclass(frozen=True, eq=False)
class TaskGraspScan:
    """One TaskGrasp object scan.

    Attributes:
        name: the object id, i.e. the scan folder's name (``"018_mug"``).
        cloud: ``fused_pc_clean`` as a :class:`FeatureCloud` in the fused frame (with colours).
        object_centre: ``(3,)`` float64 mean of ``fused_pc_clean``'s xyz (fused frame); the
            origin of the object-centred frame the annotated grasps live in.
        grasp_ids: the annotated grasp ids, ascending (``grasps/<id>/``).
        grasps: those grasps, row ``i`` is id ``grasp_ids[i]``, in the internal convention, in
            the OBJECT-CENTRED frame; widths :data:`DEFAULT_GRIPPER.max_width`.
    """

    name: str
    cloud: FeatureCloud
    object_centre: np.ndarray
    grasp_ids: tuple[int, ...]
    grasps: GraspSet

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "object_centre", readonly(np.asarray(self.object_centre, np.float64))
        )
        if len(self.grasp_ids) != len(self.grasps):
            raise LoadError(
                f"{self.name}: {len(self.grasp_ids)} grasp ids for {len(self.grasps)} grasps"
            )

    @property
    def object_id(self) -> str:
        """Same as :attr:`name` (the TaskGrasp object id)."""
        return self.name

    @property
    def T_fused_from_object(self) -> np.ndarray:
        """``(4, 4)`` map from the object-centred frame to the fused frame (a translation)."""
        T = np.eye(4)
        T[:3, 3] = self.object_centre
        return T

    def object_centred_cloud(self) -> FeatureCloud:
        """:attr:`cloud` moved into the object-centred frame of :attr:`grasps`."""
        T = np.eye(4)
        T[:3, 3] = -self.object_centre
        return self.cloud.transformed(T)


@dataclass(frozen=True, eq=False)
class TaskGraspView:
    """One captured view of a TaskGrasp scan.

    Attributes:
        index: the view number ``i`` of the ``{i}_*`` files.
        view: the RGB-D frame (``T_world_from_camera`` is ``None``: TaskGrasp stores no pose).
        cloud: ``{i}_pc.npy``, the segmented object cloud in the view's own frame.
        T_fused_from_view: ``(4, 4)`` from ``{i}_to_fused.npy`` when present, else ``None``.
    """

    index: int
    view: RGBDView
    cloud: FeatureCloud
    T_fused_from_view: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.T_fused_from_view is not None:
            object.__setattr__(
                self, "T_fused_from_view", readonly(np.asarray(self.T_fused_from_view, np.float64))
            )


def _scan_dir(scan_dir: PathLike) -> Path:
    d = Path(scan_dir)
    if not d.is_dir():
        raise LoadError(f"{d}: not a TaskGrasp scan folder (no such folder)")
    return d


def load_taskgrasp_scan(scan_dir: PathLike) -> TaskGraspScan:
    """Read ``fused_pc_clean.npy`` and every ``grasps/<id>/grasp.npy`` of one scan folder.

    Raises:
        LoadError: the folder or ``fused_pc_clean.npy`` is missing or bad, or a grasp file is
            missing or bad (the message names the file).
    """
    d = _scan_dir(scan_dir)
    pc_path = d / "fused_pc_clean.npy"
    if not pc_path.is_file():
        raise LoadError(f"{pc_path}: missing (every TaskGrasp scan folder has it)")
    raw = load_npy(pc_path, str(pc_path))
    cloud = cloud_from_array(raw, str(pc_path))
    centre = raw[:, :3].astype(np.float64).mean(axis=0)
    gdir = d / "grasps"
    ids = (
        sorted(int(p.name) for p in gdir.iterdir() if p.is_dir() and p.name.isdigit())
        if gdir.is_dir()
        else []
    )
    if ids:
        sets = []
        for gid in ids:
            gpath = gdir / str(gid) / "grasp.npy"
            if not gpath.is_file():
                raise LoadError(f"{gpath}: missing (grasp folder {gid} has no grasp.npy)")
            one = load_grasps(gpath, "taskgrasp")
            if len(one) != 1:
                raise LoadError(f"{gpath}: holds {len(one)} grasps, expected one (4, 4) pose")
            sets.append(one)
        grasps = GraspSet(
            np.concatenate([s.rotations for s in sets]),
            np.concatenate([s.translations for s in sets]),
            np.concatenate([s.widths for s in sets]),
        )
    else:
        grasps = GraspSet.empty()
    return TaskGraspScan(
        name=d.name, cloud=cloud, object_centre=centre, grasp_ids=tuple(ids), grasps=grasps
    )


def load_taskgrasp_views(scan_dir: PathLike) -> list[TaskGraspView]:
    """Read every captured view ``i`` (found by ``{i}_color.png``) of a scan, in order of ``i``.

    Raises:
        LoadError: a view lacks its depth, intrinsics or cloud file, or any file is bad.
    """
    d = _scan_dir(scan_dir)
    indices = sorted(int(m.group(1)) for p in d.iterdir() if (m := _VIEW_RE.match(p.name)))
    views = []
    for i in indices:
        files = {k: d / f"{i}_{k}.npy" for k in ("depth", "camerainfo", "pc")}
        for path in files.values():
            if not path.is_file():
                raise LoadError(f"{path}: missing (view {i} has {i}_color.png)")
        view = load_rgbd(
            d / f"{i}_color.png",
            files["depth"],
            files["camerainfo"],
            depth_scale=1000.0,
            name=f"{d.name}/{i}",
        )
        cloud = load_cloud(files["pc"])
        to_fused = d / f"{i}_to_fused.npy"
        T = None
        if to_fused.is_file():
            T = load_npy(to_fused, str(to_fused))
            check_numeric(T, str(to_fused), "transform")
            if T.shape != (4, 4):
                raise LoadError(f"{to_fused}: expected a (4, 4) transform, got {T.shape}")
            with as_load_error(str(to_fused)):
                T = check_rigid_transform(T, "T_fused_from_view")
        views.append(TaskGraspView(index=i, view=view, cloud=cloud, T_fused_from_view=T))
    return views
