"""Memory panel: browse and filter the entries, show one beside the scene with its grasp and the
views its cloud was built from (partial entries say which side is missing), edit its task /
object text (a new revision), delete (to the trash) and restore. The entry shown beside the
scene shows while the Memory or the Features tab is in use (:data:`BESIDE_CLOUD_TABS`)."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import viser

from grim.errors import InputError
from grim.memory import entry_views
from grim.types import MemoryEntry
from grim_studio.draw import html_table
from grim_studio.panels.base import (
    BESIDE_CLOUD_TABS,
    FilterDropdowns,
    Panel,
    Services,
    entry_label,
    setv,
)
from grim_studio.state import QueryResult

log = logging.getLogger(__name__)

NONE = "(memory is empty)"


class MemoryPanel(Panel):
    """Controls of the *Memory* tab."""

    title = "Memory"

    def __init__(self, services: Services) -> None:
        super().__init__(services)
        self.summaries: list[Any] = []
        self.filtered: list[Any] = []
        self.deleted: list[str] = []
        self.shown_id: str | None = None
        gui = services.client.gui
        cb = services.callback
        ro = services.read_only

        self.counts = gui.add_markdown("")
        with gui.add_folder("Filter"):
            self.filters = FilterDropdowns(gui)
        self.table = gui.add_html("")
        with gui.add_folder("Entry"):
            self.entry = gui.add_dropdown("Entry", (NONE,), disabled=True)
            self.entry_info = gui.add_markdown("")
            self.show_button = gui.add_button("Show beside the scene", disabled=True)
            self.hide_button = gui.add_button("Hide", disabled=True)
            self.edit_object = gui.add_text("New object name", "", visible=not ro)
            self.edit_task = gui.add_text("New task", "", visible=not ro)
            self._edit_for: tuple[str, int] | None = None  # the entry the edit fields hold
            self.save_edit = gui.add_button(
                "Save edit (new revision)", disabled=True, visible=not ro
            )
            self.delete_button = gui.add_button(
                "Delete (to the trash)",
                color="red",
                icon=viser.Icon.TRASH,
                disabled=True,
                visible=not ro,
            )
        with gui.add_folder("Trash", expand_by_default=False, visible=not ro):
            self.trash = gui.add_dropdown("Deleted entry", ("(trash is empty)",), disabled=True)
            self.restore_button = gui.add_button("Restore", icon=viser.Icon.RESTORE, disabled=True)

        self.filters.on_update(cb(lambda _: self._apply_filter()))
        self.entry.on_update(cb(lambda _: self._entry_selected()))
        self.show_button.on_click(cb(lambda _: self.show_selected()))
        self.hide_button.on_click(cb(lambda _: self._hide()))
        self.save_edit.on_click(cb(lambda _: self._save_edit()))
        self.delete_button.on_click(cb(lambda _: self._delete()))
        self.restore_button.on_click(cb(lambda _: self._restore()))
        self.refresh()

    # ---- listing ---------------------------------------------------------------------------

    def on_memory_changed(self) -> None:
        self.refresh()

    def on_query_changed(self, query: QueryResult | None) -> None:
        if self.shown_id is not None and self.services.memory_view.owner != "memory":
            self.shown_id = None  # the query's overlay took the memory cloud's place
            self.hide_button.disabled = True

    def refresh(self) -> None:
        """Re-read the summaries (cheap: metadata only) and redraw the lists."""
        mem = self.services.memory
        self.summaries, self.deleted = mem.read(lambda s: (s.summaries(), s.deleted_ids()))
        with self.services.client.atomic():
            self.filters.set_summaries(self.summaries)
            self._apply_filter()
            if self.deleted:
                self.trash.options = tuple(self.deleted)
                self.trash.disabled = False
                self.restore_button.disabled = False
            else:
                self.trash.options = ("(trash is empty)",)
                self.trash.disabled = True
                self.restore_button.disabled = True

    def _apply_filter(self) -> None:
        self.filtered = [s for s in self.summaries if self.filters.matches(s)]
        n, k = len(self.summaries), len(self.filtered)
        by_source: dict[str, int] = {}
        for s in self.summaries:
            by_source[s.source] = by_source.get(s.source, 0) + 1
        src = ", ".join(f"{v} {k_}" for k_, v in sorted(by_source.items()))
        objects = len({s.object_name for s in self.summaries})
        tasks = len({s.task for s in self.summaries})
        self.counts.content = (
            f"**{n} entries** ({objects} objects, {tasks} tasks{'; ' + src if src else ''}) · "
            f"showing {k} · {len(self.deleted)} in the trash"
        )
        rows = [
            (s.object_name, s.task, s.source.replace("_", " "), s.revision) for s in self.filtered
        ]
        self.table.content = (
            html_table(("object", "task", "source", "rev"), rows, max_height_px=230) if rows else ""
        )
        labels = tuple(entry_label(s) for s in self.filtered)
        if labels:
            current = self.entry.value if self.entry.value in labels else labels[0]
            self.entry.options = labels
            setv(self.entry, current)
            self.entry.disabled = False
        else:
            self.entry.options = (NONE if not self.summaries else "(no entry matches)",)
            self.entry.disabled = True
        self._entry_selected()

    def selected_summary(self) -> Any | None:
        labels = [entry_label(s) for s in self.filtered]
        if self.entry.value in labels:
            return self.filtered[labels.index(self.entry.value)]
        return None

    def _entry_selected(self) -> None:
        s = self.selected_summary()
        has = s is not None
        for h in (self.show_button, self.save_edit, self.delete_button):
            h.disabled = not has
        if s is None:
            self.entry_info.content = ""
            return
        views = entry_views(self.services.memory.read(lambda st: st.provenance(s.id)))
        self.entry_info.content = (
            f"`{s.id}` rev {s.revision} · {s.source} · {s.n_points:,} points · "
            f"features {s.feature_model or 'none'} · text {s.text_model or 'none'} · {s.created}"
            f"  \n**Views:** {'not recorded' if views is None else views.describe()}"
        )
        # Only a newly selected entry (or a new revision of it) refills the edit fields: a
        # refresh from another tab's or process's write must not wipe what the user is typing.
        if self._edit_for != (s.id, s.revision):
            self._edit_for = (s.id, s.revision)
            setv(self.edit_object, s.object_name)
            setv(self.edit_task, s.task)

    # ---- showing ---------------------------------------------------------------------------

    def show_selected(self) -> MemoryEntry:
        s = self.selected_summary()
        if s is None:
            raise InputError("choose an entry first")
        entry = self.services.memory.read(lambda st: st.get(s.id))
        self.show_entry(entry)
        return entry

    def show_entry(self, entry: MemoryEntry) -> None:
        """Draw ``entry`` beside the scene object (to its +x side), with its grasp."""
        from grim_studio.draw import wxyz_position_to_pose

        cam = self.services.client.camera
        right = wxyz_position_to_pose(cam.wxyz, cam.position)[:3, 0]
        right = right - right[2] * np.array([0.0, 0.0, 1.0])  # keep the two objects level
        if np.linalg.norm(right) < 1e-6:
            right = np.array([1.0, 0.0, 0.0])
        scene = self.services.scene
        T = beside_pose(entry, scene.object_cloud.points if scene else None, right)
        view = self.services.memory_view
        view.set_wanted(True)
        view.show(
            entry,
            T,
            colors=self.services.features.memory_colors(entry),
            owner="memory",
            tabs=BESIDE_CLOUD_TABS,
        )
        view.show_grasp(True)
        self.shown_id = entry.id
        self.hide_button.disabled = False

    def _hide(self) -> None:
        self.services.memory_view.hide()
        self.shown_id = None
        self.hide_button.disabled = True

    # ---- writing ---------------------------------------------------------------------------

    def _save_edit(self) -> None:
        s = self.selected_summary()
        if s is None:
            raise InputError("choose an entry first")
        obj, task = self.edit_object.value.strip(), self.edit_task.value.strip()
        if not obj or not task:
            raise InputError("object name and task must not be empty")
        changes: dict[str, Any] = {}
        if obj != s.object_name:
            changes["object_name"] = obj
        if task != s.task or obj != s.object_name:  # the embedding holds both
            changes["task"] = task
            enc = self.services.models.text_encoder()
            with self.services.models.lock:
                from grim.retrieve import entry_task_embedding

                changes["task_embedding"] = entry_task_embedding(task, obj, enc)
            changes["text_model"] = enc.id
        if not changes:
            raise InputError("nothing changed: edit the object name or the task first")
        new = self.services.memory.write(lambda st: st.correct(s.id, **changes))
        log.info(
            "client %s: edited %s (revision %d)",
            self.services.client.client_id,
            new.id,
            new.revision,
        )
        self.services.notify("Entry updated", f"{new.id} is now revision {new.revision}", seconds=4)
        self.services.memory_changed()

    def _delete(self) -> None:
        s = self.selected_summary()
        if s is None:
            raise InputError("choose an entry first")
        self.services.memory.write(lambda st: st.delete(s.id))
        log.info("client %s: deleted %s (to the trash)", self.services.client.client_id, s.id)
        if self.shown_id == s.id:
            self._hide()
        self.services.notify(
            "Entry deleted",
            f"{s.id} moved to the trash (Trash → Restore brings it back)",
            seconds=5,
        )
        self.services.memory_changed()

    def _restore(self) -> None:
        eid = self.trash.value
        if eid not in self.deleted:
            raise InputError("choose a deleted entry first")
        self.services.memory.write(lambda st: st.restore(eid))
        log.info("client %s: restored %s", self.services.client.client_id, eid)
        self.services.notify("Entry restored", eid, seconds=4)
        self.services.memory_changed()


def beside_pose(
    entry: MemoryEntry, scene_object: np.ndarray | None, right: np.ndarray | None = None
) -> np.ndarray:
    """``T_world_from_memory`` that puts the entry's cloud next to the scene object: towards
    ``-right`` (the screen's left, away from the control panel; default ``-x``), centres level,
    a gap of a quarter of the larger object between them."""
    mem = entry.cloud.points.astype(np.float64)
    m_centre = (mem.min(axis=0) + mem.max(axis=0)) / 2.0
    T = np.eye(4)
    if scene_object is None or len(scene_object) == 0:
        T[:3, 3] = -m_centre
        return T
    s_centre = (scene_object.min(axis=0) + scene_object.max(axis=0)) / 2.0
    side = -np.array([1.0, 0.0, 0.0]) if right is None else -np.asarray(right, dtype=np.float64)
    side = side / np.linalg.norm(side)
    half = lambda pts, c: float(np.max(np.abs((pts - c) @ side)))  # noqa: E731
    gap = 0.25 * max(float(np.ptp(scene_object, axis=0).max()), float(np.ptp(mem, axis=0).max()))
    offset = half(scene_object, s_centre) + gap + half(mem, m_centre)
    T[:3, 3] = s_centre + offset * side - m_centre
    return T
