"""Demonstration panel: teach GRIM a grasp by clicking on the scene object.

Arm the click mode and click the object: the click ray picks the nearest cloud point under the
cursor (:func:`grim_studio.draw.pick_point`), a gripper appears there approaching along the
inward surface normal (normals from :func:`grim.candidates.estimate_normals`, turned to face the
camera), and a transform gizmo adjusts it. *Save as new entry* stores the scene object's cloud
and features with the grasp (source ``expert_demo``), thinned to the point budget of the shipped
entries (:func:`grim.memory.thin_to_entry_budget`); its task is the short task a query names
(:func:`grim.retrieve.task_from_query`: "pour", not "pour water from the mug"), filled in after
each query and free to edit. *Save correction* stores the grasp as a new
revision of the retrieved entry, mapped into that entry's frame with the alignment.

An entry saved from one RGB-D view is partial: its provenance records the view and where the
camera was (:func:`grim.memory.single_view`), and the tab says which side is missing. *Add the
scene object as a view* then registers another view of the same object, loaded as the scene, to
a chosen entry and merges it in as a new revision (:func:`grim.memory.merge_view`); a view that
does not register is refused and the entry stays as it was.

A save cannot run twice: its button is disabled while it runs, and stays disabled until the
gripper, its width, the task or the object name changes (a second click on the same gripper is
refused, never a duplicate entry). The gripper, its gizmo and the clicked point show only while
the Teach tab is in use (:data:`~grim_studio.panels.base.TEACH_TABS`).
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import numpy as np
import viser

from grim.errors import InputError, RegistrationError
from grim.gripper import DEFAULT_GRIPPER
from grim.memory import (
    EntryViews,
    MergedView,
    camera_direction,
    merge_view,
    thin_to_entry_budget,
    with_views,
)
from grim.retrieve import task_from_query
from grim.types import Grasp, MemoryEntry, RGBDView, utc_now
from grim_studio.draw import (
    DEMO_COLOR,
    default_demo_frame,
    gripper_mesh,
    pick_point,
    pose_to_wxyz_position,
    wxyz_position_to_pose,
)
from grim_studio.panels.base import TEACH_TABS, Panel, Services, entry_label, setv
from grim_studio.state import QueryResult, SceneState

log = logging.getLogger(__name__)

GIZMO_NODE = "/demo/gizmo"
GRIPPER_NODE = "/demo/gizmo/gripper"
MARKER_NODE = "/demo/clicked"
NO_ENTRY = "(no entry yet)"
SAME_OBJECT_SHOWN = 50
"""At most this many entries named like the scene's object are offered to add a view to."""
VIEWS_HINT = (
    "An entry saved from one RGB-D view holds only the side its camera saw. To fill it in, "
    "load another view of the same object (Scene tab), choose the entry here and add the view."
)


def view_camera(view: RGBDView) -> np.ndarray:
    """The camera centre of ``view`` in the scene frame (a view without a pose was taken in the
    scene's frame: its camera sits at the origin)."""
    pose = view.T_world_from_camera
    return np.zeros(3) if pose is None else np.asarray(pose, dtype=np.float64)[:3, 3].copy()


def scene_views(scene: SceneState, points: np.ndarray) -> EntryViews | None:
    """The views the scene object ``points`` were seen in, with their camera directions;
    ``None`` for a cloud file, whose views are not known."""
    if not scene.views:
        return None
    dirs = [camera_direction(points, view_camera(v)) for v in scene.views]
    return EntryViews(len(scene.views), np.array(dirs))


def scene_camera(scene: SceneState) -> np.ndarray | None:
    """The camera centre of the scene's (first) view, or ``None`` for a cloud file."""
    return view_camera(scene.views[0]) if scene.views else None


class DemoPanel(Panel):
    """Controls of the *Teach* tab."""

    title = "Teach"

    def __init__(self, services: Services) -> None:
        super().__init__(services)
        self.clicked_point: np.ndarray | None = None
        self.clicked_index: int | None = None
        self.pose: np.ndarray | None = None
        self.saved: list[MemoryEntry] = []
        self.merges: list[MergedView] = []
        """Every view added in this tab (the merge records, newest last)."""
        self._entry_labels: dict[str, str] = {}
        self._normals: tuple[int, np.ndarray] | None = None
        self._gizmo: viser.TransformControlsHandle | None = None
        self._gripper: viser.MeshHandle | None = None
        self._marker: viser.IcosphereHandle | None = None
        self._scene_cloud: Any = None  # the cloud of the scene the fields were filled for
        self._saved_new_key: tuple[Any, ...] | None = None
        self._saved_correction_key: tuple[Any, ...] | None = None
        self._task_from: str | None = None  # the query sentence the task was filled from
        self._task_filled = ""  # the task it gave
        gui = services.client.gui
        cb = services.callback
        ro = services.read_only

        self.info = gui.add_markdown(
            "Read-only studio: demonstrations cannot be saved."
            if ro
            else "Arm the click mode, then click the scene object."
        )
        self.arm_button = gui.add_button(
            "Click on the object to place a gripper",
            icon=viser.Icon.POINTER,
            disabled=True,
            visible=not ro,
        )
        self.width = gui.add_slider(
            "Width (m)",
            0.0,
            DEFAULT_GRIPPER.max_width,
            0.001,
            DEFAULT_GRIPPER.max_width,
            visible=not ro,
        )
        self.depth = gui.add_slider(
            "Depth past the surface (m)", -0.02, 0.04, 0.001, 0.0, visible=not ro
        )
        self.task = gui.add_text("Task", services.config.task, visible=not ro)
        self.task_info = gui.add_markdown("", visible=False)
        self.object_name = gui.add_text("Object name", "", visible=not ro)
        self.save_new = gui.add_button(
            "Save as new entry", icon=viser.Icon.DEVICE_FLOPPY, disabled=True, visible=not ro
        )
        self.save_correction = gui.add_button(
            "Save correction of the retrieved entry", disabled=True, visible=not ro
        )
        self.clear_button = gui.add_button("Remove the gripper", disabled=True, visible=not ro)
        with gui.add_folder("More views of an entry", visible=not ro):
            self.views_info = gui.add_markdown(VIEWS_HINT)
            self.view_entry = gui.add_dropdown("Entry to add the view to", (NO_ENTRY,))
            self.add_view_button = gui.add_button(
                "Add the scene object as a view of this entry", disabled=True
            )

        self.arm_button.on_click(cb(lambda _: self.set_armed(not self.armed)))
        self.width.on_update(cb(lambda _: self._redraw_gripper()))
        self.depth.on_update(cb(lambda _: self._apply_depth()))
        self.task.on_update(cb(lambda _: self._task_changed()))
        self.object_name.on_update(cb(lambda _: self._object_name_changed()))
        self.save_new.on_click(cb(lambda _: self.save_as_new()))
        self.save_correction.on_click(cb(lambda _: self.save_as_correction()))
        self.clear_button.on_click(cb(lambda _: self._clear()))
        self.view_entry.on_update(cb(lambda _: self._update_add_view()))
        self.add_view_button.on_click(cb(lambda _: self.add_view()))
        if not ro:
            self._list_entries()

    # ---- events ----------------------------------------------------------------------------

    def on_scene_changed(self, scene: SceneState | None) -> None:
        self.set_armed(False)
        self._clear()
        self._normals = None
        self.arm_button.disabled = scene is None or self.services.read_only
        if scene is not None and scene.cloud is not self._scene_cloud:
            # The first scene fills empty fields; another scene's texts replace the old ones.
            first = self._scene_cloud is None
            if not first or not self.object_name.value:
                setv(self.object_name, scene.name.rsplit(".", 1)[0])
            if not first or not self.task.value.strip():
                task = scene.tasks[0] if scene.tasks else self.services.config.task
                if task or not first:
                    setv(self.task, task)  # the example scene's suggested task
            self._scene_cloud = scene.cloud
            self._task_from = None
            self.task_info.visible = False
        self._update_add_view()

    def view_state(self) -> dict[str, Any]:
        return {"task": str(self.task.value), "object_name": str(self.object_name.value)}

    def restore_view(self, state: dict[str, Any]) -> None:
        for handle, key in ((self.task, "task"), (self.object_name, "object_name")):
            if isinstance(state.get(key), str):
                setv(handle, state[key])

    def on_tab_changed(self, tab: str) -> None:
        self._apply_scope()

    def in_scope(self) -> bool:
        """Whether the tab in use shows the gripper (:data:`TEACH_TABS`)."""
        return self.services.active_tab in TEACH_TABS

    def _apply_scope(self) -> None:
        for handle in (self._gizmo, self._marker):  # the gripper is the gizmo's child
            if handle is not None:
                handle.visible = self.in_scope()

    def on_memory_changed(self) -> None:
        if not self.services.read_only:
            self._list_entries()

    def on_query_changed(self, query: QueryResult | None) -> None:
        self._update_correction()
        if query is not None:
            if query.entry is not None:
                setv(self.object_name, query.entry.object_name)
            if query.task != self._task_from:  # the same query again keeps what was typed
                self._fill_task(query.task)
        if not self.services.read_only:
            self._list_entries()  # the retrieved entry is one a view could belong to

    def _fill_task(self, sentence: str) -> None:
        """Fill *Task* with the short task ``sentence`` names (the memory's own task names,
        from its catalog) and say where it came from."""
        known = self.services.memory.read(lambda st: st.catalog()).task_names()
        task = task_from_query(sentence, known, str(self.object_name.value))
        self._task_from, self._task_filled = sentence, task
        setv(self.task, task)
        kind = "a task of the memory" if task in known else "a new task"
        self.task_info.content = (
            f"Task `{task}` ({kind}) from your query “{sentence.strip()}”; edit it if the "
            "grasp is for something else."
        )
        self.task_info.visible = not self.services.read_only

    def _task_changed(self) -> None:
        self._update_save_buttons()
        if self.task.value.strip() != self._task_filled:  # typed over: the line is stale
            self.task_info.visible = False

    def _update_correction(self) -> None:
        self._update_save_buttons()

    def _save_key(self) -> tuple[Any, ...] | None:
        """What a save would store (the gripper, its width, the task, the object name), or
        ``None`` without a gripper."""
        if self.pose is None:
            return None
        return (
            self.pose.tobytes(),
            float(self.width.value),
            self.task.value.strip(),
            self.object_name.value.strip(),
        )

    def _correction_key(self) -> tuple[Any, ...] | None:
        """What *Save correction* would store: :meth:`_save_key` and the entry it revises."""
        key, q = self._save_key(), self.services.query
        if key is None or q is None or q.entry is None:
            return None
        return (*key, q.entry.id, q.entry.revision)

    def changed_since_save(self) -> bool:
        """Whether the placed gripper (or its texts) differs from the last new entry saved."""
        key = self._save_key()
        return key is not None and key != self._saved_new_key

    def _update_save_buttons(self) -> None:
        """*Save as new entry* needs a placed gripper not saved as it is; *Save correction*
        also a retrieved, aligned entry."""
        key = self._save_key()
        q = self.services.query
        has_entry = q is not None and q.entry is not None and q.alignment is not None
        self.save_new.disabled = key is None or key == self._saved_new_key
        correction = self._correction_key()
        self.save_correction.disabled = (
            not has_entry or correction is None or correction == self._saved_correction_key
        )

    # ---- clicking --------------------------------------------------------------------------

    @property
    def armed(self) -> bool:
        """Whether the next click in the 3D view places the gripper."""
        return self.services.clicks.is_armed("demo")

    def set_armed(self, on: bool) -> None:
        if on and self.services.scene is None:
            raise InputError("load a scene first (Scene tab)")
        self.arm_button.label = (
            "Cancel clicking" if on else "Click on the object to place a gripper"
        )
        self.arm_button.color = "orange" if on else None
        if on:
            self.info.content = "Click on the scene object where the fingers should close."
            self.services.clicks.arm("demo", self.handle_click)
        else:
            self.services.clicks.disarm("demo")

    def _object_normals(self) -> np.ndarray:
        from grim.candidates import estimate_normals

        scene = self.services.scene
        assert scene is not None
        obj = scene.object_cloud
        key = id(scene.object_index)
        if self._normals is None or self._normals[0] != key:
            normals = obj.normals if obj.normals is not None else estimate_normals(obj.points)
            self._normals = (key, np.asarray(normals, dtype=np.float64))
        return self._normals[1]

    def handle_click(self, event: viser.SceneClickEvent) -> None:
        """A click in click mode: place the gripper at the picked surface point."""
        scene = self.services.scene
        if scene is None:
            return
        obj = scene.object_cloud
        hit = pick_point(
            obj.points, event.ray_origin, event.ray_direction, self.services.pick_tolerance()
        )
        if hit is None:
            self.services.notify(
                "Missed the object",
                "Click on a point of the scene object.",
                color="yellow",
                seconds=3,
            )
            return
        self.place_at(hit, np.asarray(event.ray_origin, dtype=np.float64))
        self.set_armed(False)

    def place_at(self, index: int, eye: np.ndarray) -> np.ndarray:
        """Put the gripper on object point ``index``, approaching along the inward normal as
        seen from ``eye`` (the camera position); returns the pose."""
        scene = self.services.scene
        assert scene is not None
        p = scene.object_cloud.points[index].astype(np.float64)
        n = self._object_normals()[index]
        if float(n @ (eye - p)) < 0:  # the outward normal faces the camera
            n = -n
        cam_R = wxyz_position_to_pose(
            self.services.client.camera.wxyz, self.services.client.camera.position
        )[:3, :3]
        R = default_demo_frame(-n, cam_R[:, 0])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = p + float(self.depth.value) * R[:, 0]
        self.clicked_point = p
        self.clicked_index = int(index)
        self.pose = T
        self._draw_gizmo()
        self._update_info()
        return T

    # ---- the gizmo -------------------------------------------------------------------------

    def _draw_gizmo(self) -> None:
        assert self.pose is not None
        scn = self.services.client.scene
        wxyz, pos = pose_to_wxyz_position(self.pose)
        if self._gizmo is None:
            self._gizmo = scn.add_transform_controls(
                GIZMO_NODE,
                scale=0.08,
                line_width=3.0,
                wxyz=wxyz,
                position=pos,
                depth_test=False,
                visible=self.in_scope(),
            )
            self._gizmo.on_update(self.services.callback(self._on_gizmo))
        else:
            with self.services.client.atomic():
                self._gizmo.wxyz = wxyz
                self._gizmo.position = pos
        self._redraw_gripper()
        if self.clicked_point is not None:
            self._marker = scn.add_icosphere(
                MARKER_NODE,
                radius=0.003,
                color=(255, 255, 0),
                position=self.clicked_point,
                visible=self.in_scope(),
            )
        self.clear_button.disabled = False
        self._update_save_buttons()

    def _redraw_gripper(self) -> None:
        if self._gizmo is None:
            return
        verts, faces = gripper_mesh(float(self.width.value))
        self._gripper = self.services.client.scene.add_mesh_simple(
            GRIPPER_NODE, verts, faces, color=DEMO_COLOR, opacity=0.9
        )
        self._update_save_buttons()

    def _on_gizmo(self, event: viser.TransformControlsEvent) -> None:
        assert self._gizmo is not None
        self.pose = wxyz_position_to_pose(self._gizmo.wxyz, self._gizmo.position)
        self._update_info()
        self._update_save_buttons()

    def _apply_depth(self) -> None:
        if self.pose is None or self.clicked_point is None:
            return
        self.pose = self.pose.copy()
        self.pose[:3, 3] = self.clicked_point + float(self.depth.value) * self.pose[:3, 0]
        self._draw_gizmo()

    def _update_info(self) -> None:
        if self.pose is None or self.clicked_point is None:
            return
        c = self.pose[:3, 3]
        d = float(np.linalg.norm(c - self.clicked_point))
        a = self.pose[:3, 0]
        self.info.content = (
            f"Clicked point ({', '.join(f'{v:.3f}' for v in self.clicked_point)}) m · gripper centre "
            f"{1e3 * d:.1f} mm from it · approach ({', '.join(f'{v:.2f}' for v in a)})  \n"
            "Drag the gizmo to adjust, then save."
        )

    def _clear(self) -> None:
        if self._gizmo is not None:
            self._gizmo.remove()
        self._gizmo = None
        self._gripper = None
        if self._marker is not None:
            self._marker.remove()
        self._marker = None
        self.pose = None
        self.clicked_point = None
        self.clicked_index = None
        self.save_new.disabled = True
        self.save_correction.disabled = True
        self.clear_button.disabled = True

    # ---- saving ----------------------------------------------------------------------------

    def current_grasp(self) -> Grasp:
        if self.pose is None:
            raise InputError("place a gripper first: arm the click mode and click the object")
        return Grasp(self.pose, float(self.width.value))

    def _texts(self) -> tuple[str, str]:
        task, obj = self.task.value.strip(), self.object_name.value.strip()
        if not task:
            raise InputError("task: type what this grasp is for")
        if not obj:
            raise InputError("object name: type what the object is")
        return task, obj

    def save_as_new(self) -> MemoryEntry:
        """Store the scene object (cloud + features) with the placed grasp as a new entry
        (refused when this gripper, with these texts, is already saved)."""
        grasp = self.current_grasp()
        key = self._save_key()
        if key == self._saved_new_key and self.saved:
            raise InputError(
                f"this gripper is already saved as {self.saved[-1].id}: move it, or change "
                "its width, the task or the object name, to save another entry"
            )
        self.save_new.disabled = True  # while it runs
        try:
            saved = self._save_as_new(grasp)
        finally:
            self._update_save_buttons()
        return saved

    def _save_as_new(self, grasp: Grasp) -> MemoryEntry:
        services = self.services
        key = self._save_key()
        task, obj = self._texts()
        scene = services.scene
        assert scene is not None
        full = services.features.ensure()
        # the views are those of the object as seen (its whole cloud), then it is thinned
        views = scene_views(scene, full.points)
        cloud = thin_to_entry_budget(full, services.config.entry_points)
        enc = services.models.text_encoder()
        with services.models.lock:
            from grim.retrieve import entry_task_embedding

            emb = entry_task_embedding(task, obj, enc)
        note = f"expert demonstration in GRIM Studio on scene {scene.name!r} ({utc_now()})"

        def add(store: object) -> MemoryEntry:
            entry = MemoryEntry(
                id=store.new_id(obj, task),  # type: ignore[attr-defined]
                object_name=obj,
                task=task,
                cloud=cloud,
                grasp=grasp,
                source="expert_demo",
                provenance=note if views is None else with_views(note, views),
                task_embedding=emb,
                text_model=enc.id,
            )
            return store.add(entry)  # type: ignore[attr-defined,no-any-return]

        saved = services.memory.write(add)
        self.saved.append(saved)
        self._saved_new_key = key
        log.info(
            "client %s: saved a new entry %s (%s, task %r, %d of %d points)",
            services.client.client_id,
            saved.id,
            obj,
            task,
            len(saved.cloud),
            len(full),
        )
        thinned = f" (thinned from {len(full):,})" if len(saved.cloud) < len(full) else ""
        services.notify(
            "Demonstration saved",
            f"new entry {saved.id}: {obj} · {task} · {len(saved.cloud):,} points{thinned}",
            color="green",
            seconds=5,
        )
        services.memory_changed()
        self._choose_entry(saved.id)
        if views is not None and views.partial:
            self._say_partial(saved.id, views)
        return saved

    def _say_partial(self, entry_id: str, views: EntryViews) -> None:
        """Tell the user the entry is partial, which side is missing, and how to fill it in."""
        text = (
            f"Partial entry `{entry_id}`: {views.describe()}. Load another view of the same "
            "object (Scene tab), then press *Add the scene object as a view of this entry*."
        )
        self.views_info.content = text
        self.services.notify("Partial entry", text.replace("`", "").replace("*", ""), seconds=12)

    def save_as_correction(self) -> MemoryEntry:
        """Store the placed grasp as a new revision of the retrieved entry (in its frame);
        refused when this gripper is already saved as that correction."""
        key = self._correction_key()
        if key is not None and key == self._saved_correction_key:
            raise InputError("this correction is already saved: move the gripper to save another")
        self.save_correction.disabled = True  # while it runs
        try:
            return self._save_as_correction()
        finally:
            self._update_save_buttons()

    def _save_as_correction(self) -> MemoryEntry:
        services = self.services
        q = services.query
        if q is None or q.entry is None or q.alignment is None:
            raise InputError("run a query first: a correction revises the retrieved entry")
        grasp_scene = self.current_grasp()
        task, obj = self._texts()
        grasp_memory = Grasp(q.alignment.scene_pose_in_memory(grasp_scene.pose), grasp_scene.width)
        entry = q.entry
        note = f"[grasp corrected in GRIM Studio on scene {services.scene.name if services.scene else '?'!r} ({utc_now()})]"
        changes: dict[str, Any] = {
            "grasp": grasp_memory,
            "provenance": f"{entry.provenance}\n{note}" if entry.provenance else note,
        }
        if obj != entry.object_name:
            changes["object_name"] = obj
        if task != entry.task or obj != entry.object_name:  # the embedding holds both
            enc = services.models.text_encoder()
            with services.models.lock:
                from grim.retrieve import entry_task_embedding

                changes["task_embedding"] = entry_task_embedding(task, obj, enc)
            changes["task"] = task
            changes["text_model"] = enc.id
        saved = services.memory.write(lambda s: s.correct(entry.id, **changes))
        self.saved.append(saved)
        log.info(
            "client %s: saved a correction of %s (revision %d)",
            services.client.client_id,
            saved.id,
            saved.revision,
        )
        services.memory_changed()
        # Show GRIM's answer from the corrected entry (same query, same candidates).
        services.transfer_from(saved.id)
        self._saved_correction_key = self._correction_key()  # this gripper on the new revision
        services.notify(
            "Correction saved",
            f"{saved.id} is now revision {saved.revision}",
            color="green",
            seconds=5,
        )
        return saved

    # ---- more views of an entry --------------------------------------------------------------

    def _list_entries(self) -> None:
        """Offer the entries a view could belong to, keeping the current choice: those saved in
        this tab, the query's retrieved entry and the first :data:`SAME_OBJECT_SHOWN` entries
        named like the *Object name* field (read from the catalog: no entry is opened)."""
        catalog = self.services.memory.read(lambda st: st.catalog())
        ids: list[str] = [e.id for e in reversed(self.saved)]
        q = self.services.query
        if q is not None and q.entry is not None:
            ids.append(q.entry.id)
        name = str(self.object_name.value).strip()
        if name:
            ids += [str(catalog.ids[i]) for i in catalog.named(name)[:SAME_OBJECT_SHOWN]]
        rows = [r for r in (catalog.get(i) for i in dict.fromkeys(ids)) if r is not None]
        self._entry_labels = {entry_label(r): r.id for r in rows}
        labels = tuple(self._entry_labels) or (NO_ENTRY,)
        current = self.view_entry.value if self.view_entry.value in labels else labels[0]
        self.view_entry.options = labels
        setv(self.view_entry, current)
        self._update_add_view()

    def _object_name_changed(self) -> None:
        self._update_save_buttons()
        if not self.services.read_only:
            self._list_entries()

    def _choose_entry(self, entry_id: str) -> None:
        label = next((k for k, v in self._entry_labels.items() if v == entry_id), None)
        if label is not None:
            setv(self.view_entry, label)
        self._update_add_view()

    def chosen_entry_id(self) -> str | None:
        """The id of the entry the *add view* button adds to, or ``None``."""
        return self._entry_labels.get(str(self.view_entry.value))

    def _update_add_view(self) -> None:
        ok = self.services.scene is not None and self.chosen_entry_id() is not None
        self.add_view_button.disabled = self.services.read_only or not ok

    def add_view(self) -> MergedView | None:
        """Register the scene object (another view of the chosen entry's object) to the entry,
        merge it in and store the result as a new revision; ``None`` when it was refused."""
        services = self.services
        scene = services.scene
        entry_id = self.chosen_entry_id()
        if scene is None or entry_id is None:
            raise InputError("load another view of the object (Scene tab) and choose an entry")
        cloud = services.features.ensure()
        entry = services.memory.read(lambda st: st.get(entry_id))
        note = f"scene {scene.name!r} in GRIM Studio ({utc_now()})"
        with services.busy("Adding the view", f"registering {len(cloud):,} points to {entry_id}"):
            try:
                merged = merge_view(entry, cloud, camera_position=scene_camera(scene), note=note)
            except RegistrationError as exc:
                self.views_info.content = f"**View refused.** {exc}"
                services.notify("View refused", str(exc), color="red", seconds=None)
                return None
        saved = services.memory.write(
            lambda st: st.correct(
                entry.id,
                cloud=merged.entry.cloud,
                provenance=merged.entry.provenance,
                expected_revision=entry.revision,
            )
        )
        result = dataclasses.replace(merged, entry=saved)
        self.merges.append(result)
        log.info(
            "client %s: added a view to %s (revision %d)",
            services.client.client_id,
            saved.id,
            saved.revision,
        )
        reg = merged.registration
        self.views_info.content = (
            f"`{saved.id}` (revision {saved.revision}): {merged.views.describe()}. The view "
            f"registered with fitness {reg.fitness:.2f} (RMSE {1e3 * reg.rmse:.1f} mm) and added "
            f"{merged.new_points:,} points ({merged.n_points:,} in all)."
        )
        services.notify(
            "View added",
            f"{saved.id} now has {merged.views.count} views (revision {saved.revision})",
            color="green",
            seconds=6,
        )
        services.memory_changed()
        return result
