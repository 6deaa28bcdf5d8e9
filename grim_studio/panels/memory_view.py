"""The memory cloud node: one memory entry's cloud and grasp, drawn at a pose in the scene.

The cloud is sent once per entry at ``/memory/cloud``; its grasp is a child mesh, so moving the
node (browsing beside the scene, stepping the alignment) moves both with one pose update and
never re-sends the cloud.

The node shows only in the tabs it belongs to (``tabs`` of :meth:`MemoryView.show`: the
query's overlay in Query, Align and Grasps; an entry shown beside the scene in Memory), and
only while the user wants it (the Grasps tab's *Memory cloud* box).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import viser

from grim.types import MemoryEntry
from grim_studio.draw import (
    MEMORY_CLOUD_TINT,
    MEMORY_GRASP_COLOR,
    cloud_colors,
    display_indices,
    gripper_mesh,
    point_size_for,
    pose_to_wxyz_position,
)

MEMORY_NODE = "/memory/cloud"
MEMORY_GRASP_NODE = "/memory/cloud/grasp"


class MemoryView:
    """Shows at most one memory entry in the 3D view (a service of the tab's session)."""

    def __init__(
        self,
        client: viser.ClientHandle,
        add_cloud: Callable[..., viser.PointCloudHandle],
        max_points: int,
    ) -> None:
        self.client = client
        self._add_cloud = add_cloud
        self.max_points = max_points
        self.entry: MemoryEntry | None = None
        self.handle: viser.PointCloudHandle | None = None
        self._grasp: viser.MeshHandle | None = None
        self._display_idx: np.ndarray | None = None
        self.pose = np.eye(4)
        self.scale = 1.0
        """The factor the shown entry's cloud is drawn scaled by (see :meth:`show`)."""
        self.tinted = False
        """Draw the cloud in flat orange instead of its own colours (overlaid on the scene)."""
        self.owner: str | None = None
        """Who drew the shown entry (``"query"``, ``"memory"``), ``None`` when none is shown."""
        self.tabs: frozenset[str] | None = None
        """The tabs the shown entry is drawn in (``None``: every tab)."""
        self.active_tab = ""
        self.wanted = True
        """``False`` while the user has hidden the cloud (the Grasps tab's box)."""

    def _colors(self, colors: np.ndarray | None) -> np.ndarray:
        assert self.entry is not None
        cloud = self.entry.cloud
        if colors is not None:
            return colors
        if self.tinted:
            return cloud_colors(None, len(cloud), MEMORY_CLOUD_TINT)
        return cloud_colors(cloud.colors, len(cloud), MEMORY_CLOUD_TINT)

    def show(
        self,
        entry: MemoryEntry,
        T_world_from_memory: np.ndarray,
        colors: np.ndarray | None = None,
        *,
        tint: bool = False,
        owner: str | None = None,
        tabs: frozenset[str] | None = None,
        scale: float = 1.0,
    ) -> None:
        """Draw ``entry`` at a pose (re-sends the cloud only when the entry or its scale
        changes), for ``owner``, shown in the ``tabs`` (``None``: all).

        ``tint`` draws it flat orange (when overlaid on the scene) unless ``colors`` are given.
        ``scale``: the entry's cloud and grasp position scaled about its frame's origin first
        (an alignment that scaled the memory, :attr:`grim.AlignmentResult.memory_scale`: its
        poses map the scaled frame)."""
        retint = tint != self.tinted
        self.tinted = tint
        self.owner = owner
        self.tabs = tabs
        if (
            self.entry is None
            or self.entry.id != entry.id
            or self.entry.revision != entry.revision
            or self.handle is None
            or scale != self.scale
        ):
            self.entry = entry
            self.scale = float(scale)
            cloud = entry.cloud
            self._display_idx = display_indices(len(cloud), self.max_points)
            cols = self._colors(colors)
            wxyz, pos = pose_to_wxyz_position(T_world_from_memory)
            self.handle = self._add_cloud(
                MEMORY_NODE,
                cloud.points[self._display_idx] * np.float32(self.scale),
                cols[self._display_idx],
                point_size=point_size_for(cloud.points, len(self._display_idx)),
                point_shape="circle",
                wxyz=wxyz,
                position=pos,
                visible=self.wanted and self.in_scope,
            )
            verts, faces = gripper_mesh(entry.grasp.width)
            grasp_pose = np.array(entry.grasp.pose, dtype=np.float64)
            grasp_pose[:3, 3] *= self.scale
            gw, gp = pose_to_wxyz_position(grasp_pose)
            self._grasp = self.client.scene.add_mesh_simple(
                MEMORY_GRASP_NODE,
                verts,
                faces,
                color=MEMORY_GRASP_COLOR,
                wxyz=gw,
                position=gp,
                opacity=0.85,
            )
            self.pose = np.asarray(T_world_from_memory, dtype=np.float64).copy()
        else:
            self.set_pose(T_world_from_memory)
            if retint or colors is not None:
                self.recolor(colors)
        self._apply_visibility()

    @property
    def in_scope(self) -> bool:
        """Whether the tab in use is one the shown entry belongs to."""
        return self.tabs is None or self.active_tab in self.tabs

    def set_active_tab(self, tab: str) -> None:
        """Another tab is in use: show the entry there or not."""
        self.active_tab = tab
        self._apply_visibility()

    def set_wanted(self, wanted: bool) -> None:
        """Show (in its tabs) or hide the entry, as the user asked."""
        self.wanted = wanted
        self._apply_visibility()

    def _apply_visibility(self) -> None:
        if self.handle is not None:
            self.handle.visible = self.wanted and self.in_scope

    def set_pose(self, T_world_from_memory: np.ndarray) -> None:
        """Move the shown entry (one orientation + one position message; no cloud sent)."""
        if self.handle is None:
            return
        wxyz, pos = pose_to_wxyz_position(T_world_from_memory)
        with self.client.atomic():
            self.handle.wxyz = wxyz
            self.handle.position = pos
        self.pose = np.asarray(T_world_from_memory, dtype=np.float64).copy()

    def recolor(self, colors: np.ndarray | None) -> None:
        """Re-send only the point colours (``None``: the entry's own colours)."""
        if self.handle is None or self.entry is None or self._display_idx is None:
            return
        self.handle.colors = self._colors(colors)[self._display_idx]

    def show_grasp(self, visible: bool) -> None:
        if self._grasp is not None:
            self._grasp.visible = visible

    def hide(self) -> None:
        if self.handle is not None:
            self.handle.remove()
        self.handle = None
        self._grasp = None
        self.entry = None
        self.owner = None
        self.tabs = None
