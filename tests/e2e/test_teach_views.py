"""Partial entries in a real headless Chromium: teach a grasp on one real RGB-D view of the
TaskGrasp 018 mug, see that the entry is partial, load a second real view of the same mug (the
mug was moved between the captures), add it to the entry, and see its view count become 2."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fixtures.scenes import write_scene_folder
from fixtures.views import real_views

from grim.memory import DEFAULT_ENTRY_POINTS, MemoryStore, entry_views
from grim_studio.panels.demo import DemoPanel
from grim_studio.panels.memory import MemoryPanel, row_label

from .driver import idle, wait_until

pytestmark = [pytest.mark.e2e, pytest.mark.slow]


@pytest.fixture
def mug_scenes(shared_data: Path, tmp_path: Path) -> tuple[Path, Path]:
    """Views 0 and 1 of the real 018_mug scan as scene folders (frame, pose, object mask)."""
    folders = []
    for i in (0, 1):
        rv = real_views().taskgrasp_mug(i)
        folders.append(
            write_scene_folder(
                rv.view, rv.mask, tmp_path / f"mug_view{i}", name=f"mug view {i}", object_name="mug"
            )
        )
    return folders[0], folders[1]


def _load(d: Any, folder: Path, name: str) -> None:
    d.tab("Scene")
    d.fill("Path", str(folder))
    d.click("Load path")
    wait_until(
        lambda: d.session.scene is not None and d.session.scene.name == name,
        timeout=90,
        what=f"{name} to load",
    )


def test_teach_on_one_view_then_add_a_second_view_of_the_same_mug(
    studio: Any, memory_dir: Path, mug_scenes: tuple[Path, Path]
) -> None:
    [d] = studio("teach-views")
    s = d.session
    demo = s.panel(DemoPanel)
    view0, view1 = mug_scenes

    # ---- teach on view 0: the entry is partial -----------------------------------------
    _load(d, view0, "mug view 0")
    assert len(s.scene.object_index) < len(s.scene.cloud)  # the mask's mug, not the frame
    pts = s.scene.object_cloud.points
    camera = s.scene.views[0].T_world_from_camera[:3, 3]
    # The gripper is placed through the panel (the click itself is covered by the flow test).
    s.callback(demo.place_at)(int(np.argmin(np.linalg.norm(pts - camera, axis=1))), camera)
    assert demo.pose is not None
    d.tab("Teach")
    d.fill("Object name", "mug")
    wait_until(lambda: demo.object_name.value == "mug", what="the object name")
    d.click("Save as new entry")
    wait_until(lambda: demo.saved, timeout=180, what="the demonstration to be saved")
    saved = demo.saved[-1]
    assert len(saved.cloud) == DEFAULT_ENTRY_POINTS < len(s.scene.object_cloud)  # thinned
    d.wait_text("Partial entry")
    d.wait_text("the side facing away from the camera is missing")
    d.shot("partial-entry")
    store = MemoryStore(memory_dir, create=False)
    first = entry_views(store.provenance(saved.id))
    assert first is not None and first.count == 1 and first.partial

    # ---- load view 1 and add it to the entry ---------------------------------------------
    _load(d, view1, "mug view 1")
    d.tab("Teach")
    assert demo.chosen_entry_id() == saved.id  # the entry just saved stays chosen
    d.click("Add the scene object as a view of this entry")
    wait_until(lambda: demo.merges, timeout=240, what="the view to be added")
    d.wait_text("View added")
    merged = demo.merges[-1]
    assert merged.entry.id == saved.id and merged.entry.revision == 2
    assert merged.registration.fitness >= 0.7 and merged.new_points > 1000
    d.shot("view-added")

    on_disk = MemoryStore(memory_dir, create=False).get(saved.id)
    assert on_disk.revision == 2 and len(on_disk.cloud) > len(saved.cloud)
    assert np.array_equal(on_disk.grasp.pose, saved.grasp.pose)
    assert MemoryStore(memory_dir, create=False).verify() == []

    # ---- the Memory tab shows two views --------------------------------------------------
    d.tab("Memory")
    memory_panel = s.panel(MemoryPanel)
    wait_until(lambda: saved.id in memory_panel.catalog, what="the memory list to hold the entry")
    d.fill("Object contains", "mug")  # the shipped mugs and this one: click this one's row
    wait_until(
        lambda: saved.id in [r.id for r in memory_panel.page.rows] and idle(s),  # type: ignore[union-attr]
        what="the search to list the entry",
    )
    d.click(row_label(memory_panel.catalog.get(saved.id)))  # type: ignore[arg-type]
    wait_until(
        lambda: (
            memory_panel.selected is not None
            and (memory_panel.selected.id, memory_panel.selected.revision) == (saved.id, 2)
        ),
        what="the click to select revision 2 of the entry",
    )
    d.wait_text("2 views")
    d.shot("memory-two-views")

    # ---- the same view again adds nothing: refused, the entry stays at revision 2 ---------
    d.tab("Teach")
    n_notes = len(s.notifications)
    d.click("Add the scene object as a view of this entry")
    wait_until(lambda: len(s.notifications) > n_notes, timeout=240, what="the refusal")
    assert any("adds almost no new surface" in body for _, body in s.notifications[n_notes:])
    assert MemoryStore(memory_dir, create=False).get(saved.id).revision == 2
