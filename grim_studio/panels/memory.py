"""Memory panel: search and page through the entries (a memory of any size: a page reads only
the index's name columns), select one by clicking its row, show it beside the scene with its
grasp and the views its cloud was built from (partial entries say which side is missing), edit
its task / object text (a new revision), delete (to the trash) and restore. Only the selected
entry's metadata is read, and only the shown entry's arrays. The entry shown beside the scene
shows while the Memory tab is in use (:data:`BESIDE_CLOUD_TABS`); every panel hears of each
search (the tab's bundles export what it finds)."""

from __future__ import annotations

import logging
from typing import Any, Literal

import numpy as np
import viser

from grim.errors import InputError
from grim.memory import CatalogPage, CatalogRow, EntrySummary, MemoryCatalog, entry_views
from grim.types import MemoryEntry
from grim_studio.panels.base import (
    BESIDE_CLOUD_TABS,
    Panel,
    SearchFields,
    Services,
    setv,
)
from grim_studio.state import QueryResult

log = logging.getLogger(__name__)

PAGE_SIZE = 10
"""Entries per page of the result list (one button each)."""

TRASH_SHOWN = 200
"""At most this many deleted entries are offered to restore (the first by id)."""

SELECTED_COLOR: Literal["blue"] = "blue"
ROW_COLOR: Literal["gray"] = "gray"
"""The colours of the selected entry's row and of the others (the action buttons are blue)."""


def row_label(row: CatalogRow) -> str:
    """The text of an entry's row in the result list: ``object · task — id`` (the source is a
    search field, and the row is one line wide)."""
    return f"{row.object_name} · {row.task} — {row.id}"


class MemoryPanel(Panel):
    """Controls of the *Memory* tab."""

    title = "Memory"

    def __init__(self, services: Services) -> None:
        super().__init__(services)
        self.catalog: MemoryCatalog = MemoryCatalog((), (), (), ())
        self.matches = np.zeros(0, dtype=np.int64)
        self.page: CatalogPage | None = None
        self.offset = 0
        self.selected_id: str | None = None
        self.selected: EntrySummary | None = None
        """The selected entry's metadata (read when it is selected or the memory changes)."""
        self.deleted: list[str] = []
        self.shown_id: str | None = None
        gui = services.client.gui
        cb = services.callback
        ro = services.read_only

        self.counts = gui.add_markdown("")
        with gui.add_folder("Find entries"):
            self.search = SearchFields(gui)
        self.results = gui.add_markdown("")
        self.rows: list[viser.GuiButtonHandle] = []
        self._row_ids: list[str | None] = [None] * PAGE_SIZE
        for k in range(PAGE_SIZE):
            button = gui.add_button(f"row {k + 1}", color=ROW_COLOR, visible=False)
            button.on_click(cb(lambda _, k=k: self._row_clicked(k)))
            self.rows.append(button)
        self.prev_button = gui.add_button(
            "Previous page", icon=viser.Icon.CHEVRON_LEFT, disabled=True
        )
        self.next_button = gui.add_button("Next page", icon=viser.Icon.CHEVRON_RIGHT, disabled=True)
        with gui.add_folder("Entry"):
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

        self.search.on_update(cb(lambda _: self._search(reset=True)))
        self.prev_button.on_click(cb(lambda _: self.go_to(self.offset - PAGE_SIZE)))
        self.next_button.on_click(cb(lambda _: self.go_to(self.offset + PAGE_SIZE)))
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
        """Re-read the catalog (the index's name columns, cached per store generation) and the
        trash, then redo the search, staying on the same page and entry where they remain."""
        mem = self.services.memory
        self.catalog, self.deleted = mem.read(lambda s: (s.catalog(), s.deleted_ids()))
        with self.services.client.atomic():
            if self.deleted:
                self.trash.options = tuple(self.deleted[:TRASH_SHOWN])
                self.trash.disabled = False
                self.restore_button.disabled = False
            else:
                self.trash.options = ("(trash is empty)",)
                self.trash.disabled = True
                self.restore_button.disabled = True
            self._search(reset=False)

    def _search(self, *, reset: bool) -> None:
        """Run the fields' search; ``reset`` (a new search) goes back to the first page and, when
        the selected entry is not among the results, selects the first one."""
        query = self.search.query()
        self.matches = self.catalog.search(query)
        self.services.memory_search(query)
        if reset and self.selected_id is not None:
            pos = self.catalog.position(self.selected_id)
            k = int(np.searchsorted(self.matches, pos)) if pos is not None else len(self.matches)
            if k >= len(self.matches) or self.matches[k] != pos:
                self.selected_id = None
        self.go_to(0 if reset else self.offset)

    def go_to(self, offset: int) -> None:
        """Show the page of results that holds ``offset`` (clamped to the results)."""
        page = self.catalog.page(self.matches, offset, PAGE_SIZE)
        self.page, self.offset = page, page.offset
        n, k = len(self.catalog), page.matches
        objects, tasks, by_source = self.catalog.stats()
        src = ", ".join(f"{v} {k_.replace('_', ' ')}" for k_, v in sorted(by_source.items()))
        self.counts.content = (
            f"**{n:,} entries** ({objects:,} objects, {tasks:,} tasks{'; ' + src if src else ''})"
            f" · {k:,} match · {len(self.deleted):,} in the trash"
        )
        if not page.rows:
            self.results.content = (
                "The memory is empty: save a demonstration in the Teach tab, or import a bundle."
                if n == 0
                else "No entry matches the search."
            )
        else:
            self.results.content = (
                f"Entries {page.offset + 1:,}–{page.offset + len(page.rows):,} of {k:,} "
                f"(page {page.page + 1:,} of {page.pages:,}). Click an entry to select it."
            )
        ids = [r.id for r in page.rows]
        if self.selected_id not in self.catalog:
            self.selected_id = None
        if self.selected_id is None and ids:
            self.selected_id = ids[0]  # a first entry is selected, as a list would
        with self.services.client.atomic():
            for k_, button in enumerate(self.rows):
                row = page.rows[k_] if k_ < len(page.rows) else None
                self._row_ids[k_] = None if row is None else row.id
                if row is None:
                    button.visible = False
                    continue
                button.label = row_label(row)
                button.color = SELECTED_COLOR if row.id == self.selected_id else ROW_COLOR
                button.visible = True
            self.prev_button.disabled = page.offset == 0
            self.next_button.disabled = page.offset + PAGE_SIZE >= page.matches
        self._entry_selected()

    def _row_clicked(self, k: int) -> None:
        entry_id = self._row_ids[k]
        if entry_id is not None:
            self.select(entry_id)

    def select(self, entry_id: str) -> None:
        """Select ``entry_id`` (a live entry): its row is highlighted where it is shown, and
        its details fill the *Entry* folder."""
        if entry_id not in self.catalog:
            raise InputError(f"{entry_id!r} is not an entry of this memory")
        self.selected_id = entry_id
        with self.services.client.atomic():
            for k, button in enumerate(self.rows):
                button.color = SELECTED_COLOR if self._row_ids[k] == entry_id else ROW_COLOR
        self._entry_selected()

    def selected_summary(self) -> EntrySummary | None:
        """The selected entry's metadata, or ``None`` when none is selected."""
        return self.selected

    def _entry_selected(self) -> None:
        eid = self.selected_id
        summaries = (
            [] if eid is None else self.services.memory.read(lambda st: st.summaries(ids=[eid]))
        )
        s = summaries[0] if summaries else None
        self.selected = s
        has = s is not None
        for h in (self.show_button, self.save_edit, self.delete_button):
            h.disabled = not has
        if s is None:
            self.entry_info.content = "" if eid is None else f"`{eid}` could not be read"
            return
        views = entry_views(self.services.memory.read(lambda st: st.provenance(s.id)))
        self.entry_info.content = (
            f"**{s.object_name}** · {s.task}  \n"
            f"`{s.id}` rev {s.revision} · {s.source.replace('_', ' ')} · {s.n_points:,} points · "
            f"features {s.feature_model or 'none'} · text {s.text_model or 'none'} · {s.created}"
            f"  \n**Views:** {'not recorded' if views is None else views.describe()}"
        )
        # Only a newly selected entry (or a new revision of it) refills the edit fields: a
        # refresh from another tab's or process's write must not wipe what the user is typing.
        if self._edit_for != (s.id, s.revision):
            self._edit_for = (s.id, s.revision)
            setv(self.edit_object, s.object_name)
            setv(self.edit_task, s.task)

    def view_state(self) -> dict[str, Any]:
        q = self.search
        return {
            "search": [str(h.value) for h in (q.text, q.object, q.task, q.source)],
            "offset": self.offset,
            "selected": self.selected_id,
            "shown": self.shown_id,
        }

    def restore_view(self, state: dict[str, Any]) -> None:
        values = state.get("search")
        q = self.search
        if isinstance(values, list) and len(values) == 4:
            for handle, value in zip((q.text, q.object, q.task), values[:3], strict=False):
                setv(handle, str(value))
            if values[3] in q.source.options:
                setv(q.source, values[3])
        self.go_to(int(state.get("offset") or 0))
        selected = state.get("selected")
        if isinstance(selected, str) and selected in self.catalog:
            self.select(selected)
            if state.get("shown") == selected:
                self.show_selected()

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
