"""Scene panel: load a scene cloud (path, upload, example, RGB-D frame) and pick the target
object (plane removal + clustering then a click on a cluster, and/or a crop box).

An RGB-D frame folder comes with its target already chosen by the library's one rule
(:func:`grim.segmentation.select_target`: the folder's mask, else the largest object after plane
removal); the user can pick another. The camera of the frame is the viewpoint of the
segmentation and of GRIM's candidate sampler (:func:`~grim_studio.panels.services.scene_viewpoint`).

The scene cloud is drawn at ``/scene/cloud`` in its own frame (the viewer's world frame). Clouds
over ``max_display_points`` are drawn from a fixed subset; every computation uses all points.
Loading one of the example scenes (by any route, ``--scene`` too) shows it in the *Example*
dropdown; the crop box shows only while the Scene tab is in use.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import viser

from grim.errors import InputError, LoadError
from grim.types import FeatureCloud, RGBDView
from grim_studio.draw import pick_point, wxyz_position_to_pose
from grim_studio.panels.base import SCENE_TABS, Panel, Services, over_limit, setv
from grim_studio.panels.services import ServerPaths, refuse_uploads_over, scene_viewpoint
from grim_studio.state import SceneState

CLOUD_SUFFIXES = (".ply", ".pcd", ".npz", ".npy")
"""File types the loaders read (and the upload button accepts)."""

MAX_UPLOAD_BYTES = 200 * 1024 * 1024
"""Largest cloud upload; refused as the browser announces it, before viser buffers it."""

CROP_NODE = "/scene/crop"

log = logging.getLogger(__name__)


def list_examples(folder: Path) -> list[Path]:
    """Example scenes in ``folder``: cloud files and RGB-D frame folders, sorted; ``[]`` when the
    folder is missing or empty."""
    if not folder.is_dir():
        return []
    out = []
    for p in sorted(folder.iterdir()):
        if p.name.startswith("."):
            continue
        if (p.is_file() and p.suffix.lower() in CLOUD_SUFFIXES) or p.is_dir():
            out.append(p)
    return out


def parse_intrinsics(text: str) -> np.ndarray | str:
    """``"fx, fy, cx, cy"`` as four numbers, or a ``.npy``/``.json`` path, for
    :func:`grim.io.load_intrinsics`."""
    text = text.strip()
    if not text:
        raise InputError("intrinsics: give fx, fy, cx, cy (four numbers) or a .npy / .json path")
    if text.lower().endswith((".npy", ".json")):
        return text
    try:
        vals = [float(v) for v in text.replace(",", " ").split()]
    except ValueError as exc:
        raise InputError(f"intrinsics {text!r}: not four numbers fx, fy, cx, cy") from exc
    if len(vals) != 4:
        raise InputError(
            f"intrinsics {text!r}: expected four numbers fx, fy, cx, cy, got {len(vals)}"
        )
    return np.asarray(vals)


class ScenePanel(Panel):
    """Controls of the *Scene* tab."""

    title = "Scene"

    def __init__(self, services: Services) -> None:
        super().__init__(services)
        self.picking = False
        self.labels: np.ndarray | None = None
        """``(N,)`` cluster label per scene point after *Find objects* (``-1`` = plane / noise),
        until a cluster is picked or the scene changes; ``None`` otherwise."""
        self._shown_cloud: FeatureCloud | None = None
        self._crop: viser.TransformControlsHandle | None = None
        self._crop_box: viser.BoxHandle | None = None
        gui = services.client.gui
        cb = services.callback
        self.examples = list_examples(services.config.examples_dir)
        self.server_paths = ServerPaths(services.config.path_roots())

        with gui.add_folder("Load a scene"):
            names = [p.name for p in self.examples] or ["(no example scenes yet)"]
            self.example = gui.add_dropdown("Example", names, disabled=not self.examples)
            self.load_example = gui.add_button("Load example", disabled=not self.examples)
            self.path = gui.add_text(
                "Path",
                "",
                hint="A .ply/.pcd/.npz/.npy cloud, or an RGB-D frame folder, on the server",
            )
            self.load_path_button = gui.add_button("Load path")
            self.upload = gui.add_upload_button(
                "Upload a cloud",
                mime_type=",".join(CLOUD_SUFFIXES),
                hint="A .ply/.pcd/.npz/.npy file from your computer",
            )
        with gui.add_folder("RGB-D frame", expand_by_default=False):
            self.rgb_path = gui.add_text("Colour image", "", hint="PNG/JPEG, on the server")
            self.depth_path = gui.add_text("Depth", "", hint=".npy or 16-bit .png, on the server")
            self.intrinsics = gui.add_text(
                "Intrinsics", "", hint="fx, fy, cx, cy -- or a path to a 3x3 .npy"
            )
            self.depth_scale = gui.add_number("Depth units per metre", 1000.0, min=1e-3, step=1.0)
            self.load_rgbd_button = gui.add_button("Load RGB-D frame")
        with gui.add_folder("Target object"):
            self.object_info = gui.add_markdown("Load a scene first.")
            self.segment_button = gui.add_button(
                "Find objects (remove plane, cluster)", disabled=True
            )
            self.pick_button = gui.add_button("Click a cluster to pick it", disabled=True)
            self.crop_toggle = gui.add_checkbox("Crop box", False, disabled=True)
            self.crop_size = gui.add_vector3(
                "Box size (m)",
                (0.2, 0.2, 0.2),
                min=(0.005, 0.005, 0.005),
                step=0.005,
                visible=False,
            )
            self.apply_crop = gui.add_button("Keep points in the box", visible=False)
            self.whole_button = gui.add_button("Use the whole cloud", disabled=True)

        self.load_example.on_click(
            cb(lambda _: self.load_path(self.examples[self._example_index()]))
        )
        self.load_path_button.on_click(cb(lambda _: self.load_path(Path(self.path.value.strip()))))
        self.upload.on_upload(cb(self._on_upload))
        refuse_uploads_over(services.client, self.upload, MAX_UPLOAD_BYTES, self._refuse_upload)
        self.load_rgbd_button.on_click(cb(self._on_load_rgbd))
        self.segment_button.on_click(cb(self._on_segment))
        self.pick_button.on_click(cb(self._on_pick_toggle))
        self.crop_toggle.on_update(cb(self._on_crop_toggle))
        self.crop_size.on_update(cb(self._on_crop_size))
        self.apply_crop.on_click(cb(self._on_apply_crop))
        self.whole_button.on_click(cb(self._on_whole))

    # ---- loading ---------------------------------------------------------------------------

    def _example_index(self) -> int:
        names = [p.name for p in self.examples]
        return names.index(self.example.value)

    def load_path(self, path: Path) -> None:
        """Load a cloud file, or an RGB-D frame folder (an example scene), from the server;
        only inside the allowed folders (:class:`ServerPaths`)."""
        from grim.io import load_cloud, load_scene_folder

        if not str(path) or str(path) == ".":
            raise InputError("path: type the path of a cloud file or an RGB-D frame folder")
        path = self.server_paths.check(path)
        if not path.exists():
            raise LoadError(f"{path}: no such file or folder")
        example = next((p.name for p in self.examples if p.resolve() == path), None)
        if path.is_dir():
            from grim.segmentation import select_target

            frame = load_scene_folder(path)
            with self.services.busy("Finding the target object", frame.name):
                choice = select_target(frame)
            self.set_cloud(
                frame.cloud,
                frame.name,
                views=(frame.view,),
                target=choice.indices,
                tasks=frame.tasks,
                description=frame.description,
                how=choice.description,
            )
        else:
            self.set_cloud(load_cloud(path), path.name)
        if example is not None:  # the dropdown names the example in view
            setv(self.example, example)

    def _refuse_upload(self, filename: str, size: int) -> None:
        """Called as the browser announces an upload over the limit (before any byte is kept)."""
        self.services.notify(
            "Upload refused",
            f"upload {Path(filename).name!r}: {over_limit(size, MAX_UPLOAD_BYTES)}",
            color="red",
            seconds=None,
        )

    def _on_upload(self, event: viser.GuiEvent) -> None:
        from grim.io import load_cloud_bytes

        file = self.upload.value
        name = Path(file.name).name
        if Path(name).suffix.lower() not in CLOUD_SUFFIXES:
            raise InputError(f"upload {name!r}: expected one of {', '.join(CLOUD_SUFFIXES)}")
        if len(file.content) > MAX_UPLOAD_BYTES:
            raise InputError(f"upload {name!r}: {over_limit(len(file.content), MAX_UPLOAD_BYTES)}")
        cloud = load_cloud_bytes(file.content, name)
        self.set_cloud(cloud, name)

    def _on_load_rgbd(self, _: viser.GuiEvent) -> None:
        from grim.io import load_rgbd, rgbd_to_cloud

        rgb, depth = Path(self.rgb_path.value.strip()), Path(self.depth_path.value.strip())
        if not str(rgb) or not str(depth) or str(rgb) == "." or str(depth) == ".":
            raise InputError("RGB-D: give the colour image and the depth file")
        rgb = self.server_paths.check(rgb, "colour image")
        depth = self.server_paths.check(depth, "depth")
        intrinsics = parse_intrinsics(self.intrinsics.value)
        if isinstance(intrinsics, str):
            intrinsics = str(self.server_paths.check(intrinsics, "intrinsics"))
        view = load_rgbd(
            rgb,
            depth,
            intrinsics,
            depth_scale=float(self.depth_scale.value),
        )
        cloud, _pixels = rgbd_to_cloud(view)
        self.set_cloud(cloud, rgb.stem, views=(view,))

    def set_cloud(
        self,
        cloud: FeatureCloud,
        name: str,
        *,
        views: tuple[RGBDView, ...] = (),
        target: np.ndarray | None = None,
        tasks: tuple[str, ...] = (),
        description: str = "",
        how: str = "",
    ) -> None:
        """Make ``cloud`` this tab's scene. The target object is ``target`` (point indices, e.g.
        from :func:`grim.segmentation.select_target`, found as ``how`` says) or, until the user
        picks one, the whole cloud."""
        index = np.arange(len(cloud)) if target is None or len(target) < 10 else np.asarray(target)
        scene = SceneState(
            cloud=cloud,
            name=name,
            object_index=index,
            views=views,
            tasks=tasks,
            description=description,
        )
        self.services.set_scene(scene)
        log.info(
            "client %s: loaded the scene %s (%d points, target object %d points)",
            self.services.client.client_id,
            name,
            len(cloud),
            len(index),
        )
        found = (
            ""
            if len(index) == len(cloud)
            else f"; target object: {how or f'{len(index):,} points'}"
        )
        self.services.notify("Scene loaded", f"{name}: {len(cloud):,} points{found}", seconds=4)

    def on_scene_changed(self, scene: SceneState | None) -> None:
        new_cloud = scene is None or self._shown_cloud is not scene.cloud
        self._shown_cloud = None if scene is None else scene.cloud
        self.labels = None
        self.set_picking(False)
        if new_cloud:
            self._remove_crop()
            setv(self.crop_toggle, False)
        for h in (self.segment_button, self.crop_toggle, self.whole_button):
            h.disabled = scene is None
        self.pick_button.disabled = True
        self._update_info()

    def view_state(self) -> dict[str, Any]:
        return {"example": str(self.example.value)}

    def restore_view(self, state: dict[str, Any]) -> None:
        if state.get("example") in self.example.options:  # the example in view, as it was
            setv(self.example, state["example"])

    def on_tab_changed(self, tab: str) -> None:
        if self._crop is not None:  # the box is the gizmo's child
            self._crop.visible = tab in SCENE_TABS

    def _update_info(self) -> None:
        scene = self.services.scene
        if scene is None:
            self.object_info.content = "Load a scene first."
            return
        n, m = len(scene.cloud), len(scene.object_index)
        shown = self.services.scene_view.n_shown
        lines = [
            f"Scene **{scene.name}**: {n:,} points" + (f" (drawing {shown:,})" if shown < n else "")
        ]
        if m == n:
            lines.append("Target object: **the whole cloud**")
        else:
            lines.append(f"Target object: **{m:,} points**")
        if self.labels is not None:
            k = int(self.labels.max()) + 1 if self.labels.size and self.labels.max() >= 0 else 0
            lines.append(f"{k} clusters found; click *Click a cluster* then a coloured cluster")
        self.object_info.content = "  \n".join(lines)

    # ---- picking the target object -----------------------------------------------------------

    def _on_segment(self, _: viser.GuiEvent) -> None:
        from grim.segmentation import segment_objects

        scene = self._need_scene()
        viewpoint = scene_viewpoint(scene)
        with self.services.busy("Finding objects", "removing the dominant plane and clustering"):
            seg = segment_objects(scene.cloud, viewpoint=viewpoint)
        labels = np.asarray(seg.labels, dtype=int)
        if labels.shape != (len(scene.cloud),):
            raise InputError(
                f"segmentation returned {labels.shape} labels for {len(scene.cloud)} points"
            )
        self.labels = labels  # the target object stays until a cluster is picked
        if labels.max(initial=-1) < 0:
            self.services.notify(
                "No objects found", "Everything was plane or noise; try a crop box.", color="yellow"
            )
        self.pick_button.disabled = labels.max(initial=-1) < 0
        self.services.scene_view.set_labels(labels)
        self._update_info()

    def _on_pick_toggle(self, _: viser.GuiEvent) -> None:
        self.set_picking(not self.picking)

    def set_picking(self, on: bool) -> None:
        self.picking = on
        self.pick_button.label = "Cancel picking" if on else "Click a cluster to pick it"
        if on:
            self.services.clicks.arm("scene", self.handle_click)
        else:
            self.services.clicks.disarm("scene")

    def handle_click(self, event: viser.SceneClickEvent) -> None:
        """A click in picking mode: the cluster under the cursor becomes the target object."""
        scene = self._need_scene()
        if self.labels is None:
            return
        hit = pick_point(
            scene.cloud.points,
            event.ray_origin,
            event.ray_direction,
            self.services.pick_tolerance(),
        )
        if hit is None or self.labels[hit] < 0:
            self.services.notify(
                "Nothing picked", "Click on a coloured cluster.", color="yellow", seconds=3
            )
            return
        label = int(self.labels[hit])
        self.select_object(np.flatnonzero(self.labels == label))

    def select_object(self, index: np.ndarray) -> None:
        """Make the scene points ``index`` the target object."""
        scene = self._need_scene()
        index = np.asarray(index, dtype=int)
        if index.size < 10:
            raise InputError(f"the selection has {index.size} points; an object needs at least 10")
        self.services.set_scene(replace(scene, object_index=index))

    def _on_whole(self, _: viser.GuiEvent) -> None:
        scene = self._need_scene()
        self.select_object(np.arange(len(scene.cloud)))

    # ---- crop box --------------------------------------------------------------------------

    def _on_crop_toggle(self, _: viser.GuiEvent) -> None:
        on = bool(self.crop_toggle.value)
        self.crop_size.visible = on
        self.apply_crop.visible = on
        if not on:
            self._remove_crop()
            return
        scene = self._need_scene()
        pts = scene.object_cloud.points
        centre = (pts.min(axis=0) + pts.max(axis=0)) / 2.0
        size = np.maximum(np.ptp(pts, axis=0) * 1.05, 0.01)
        setv(self.crop_size, (float(size[0]), float(size[1]), float(size[2])))
        scn = self.services.client.scene
        self._crop = scn.add_transform_controls(
            CROP_NODE, scale=float(max(size.max(), 0.05)), position=centre, disable_rotations=False
        )
        self._crop_box = scn.add_box(
            CROP_NODE + "/box", color=(255, 80, 0), dimensions=size, wireframe=True
        )

    def _on_crop_size(self, _: viser.GuiEvent) -> None:
        if self._crop_box is not None:
            w, d, h = self.crop_size.value
            self._crop_box.dimensions = (float(w), float(d), float(h))

    def _on_apply_crop(self, _: viser.GuiEvent) -> None:
        scene = self._need_scene()
        if self._crop is None:
            raise InputError("turn the crop box on first")
        T = wxyz_position_to_pose(self._crop.wxyz, self._crop.position)
        half = np.asarray(self.crop_size.value, dtype=np.float64) / 2.0
        local = (scene.cloud.points.astype(np.float64) - T[:3, 3]) @ T[:3, :3]
        inside = np.all(np.abs(local) <= half, axis=1)
        base = np.zeros(len(scene.cloud), dtype=bool)
        base[scene.object_index] = True
        setv(self.crop_toggle, False)
        self.select_object(np.flatnonzero(inside & base))

    def _remove_crop(self) -> None:
        if self._crop is not None:
            self._crop.remove()
            self._crop = None
            self._crop_box = None

    def _need_scene(self) -> SceneState:
        scene = self.services.scene
        if scene is None:
            raise InputError("load a scene first (Scene tab)")
        return scene
