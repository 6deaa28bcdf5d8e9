"""Several browser tabs on one studio, read-only mode, and errors that must not kill the server."""

from __future__ import annotations

import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from grim.memory import MemoryStore
from grim_studio.panels.demo import DemoPanel
from grim_studio.panels.memory import MemoryPanel, row_label

from .conftest import EXAMPLE
from .driver import idle, run_together, wait_until

pytestmark = pytest.mark.e2e

WRITE_CONTROLS = {
    "Memory": ("Save edit (new revision)", "Delete (to the trash)", "Import a bundle"),
    "Teach": (
        "Click on the object to place a gripper",
        "Save as new entry",
        "Save correction of the retrieved entry",
    ),
}


@pytest.mark.slow
def test_two_tabs_saving_at_once_lose_nothing_and_see_each_other(
    studio: Any, memory_dir: Path
) -> None:
    drivers = studio("tabs", tabs=2, poll_interval_s=0.5)
    n0 = len(MemoryStore(memory_dir).ids())
    for d in drivers:
        d.select("Example", EXAMPLE)
        d.click("Load example")
        wait_until(lambda d=d: d.session.scene is not None, timeout=60, what="the scene to load")
    # Place a gripper in each tab through the tab's own panel (the click itself is covered by
    # the flow test), then press both tabs' save buttons at the same moment.
    for k, d in enumerate(drivers):
        s = d.session
        pts = s.scene.object_cloud.points
        demo = s.panel(DemoPanel)
        s.callback(demo.place_at)(k * 50, pts.mean(axis=0) + np.array([0.0, -0.5, 0.3]))
        assert demo.pose is not None
    d0, d1 = drivers
    for k, d in enumerate(drivers):
        d.tab("Teach")
        d.fill("Task", ("hand over", "lift")[k])
    wait_until(lambda: d1.session.panel(DemoPanel).task.value == "lift", what="the task text")
    run_together(*(d.session.callback(d.session.panel(DemoPanel).save_as_new) for d in drivers))
    store = MemoryStore(memory_dir, create=False)
    assert len(store.ids()) == n0 + 2, [s.notifications for s in (d0.session, d1.session)]
    assert store.verify() == []
    saved = [d.session.panel(DemoPanel).saved[-1].id for d in drivers]
    assert len(set(saved)) == 2 and all(i in store.ids() for i in saved)
    # Each tab's memory list shows both new entries (the watcher refreshed them).
    for d in drivers:
        d.tab("Memory")
        d.wait_text(f"{n0 + 2} entries")
        for i in saved:
            wait_until(
                lambda d=d, i=i: i in d.session.panel(MemoryPanel).catalog,
                what=f"{i} in the list",
            )
    drivers[1].shot("memory-after-two-saves")
    # A write by another process (the CLI, a script) shows up too: the server polls the
    # store's generation counter.
    MemoryStore(memory_dir, create=False).delete(saved[0])
    for d in drivers:
        d.wait_text(f"{n0 + 1} entries")
        d.wait_text("1 in the trash")
    # Tab 1 restores it from the trash; tab 0 edits an entry's task: both tabs see both.
    trash = d1.page.get_by_text("Trash", exact=True).filter(visible=True)
    trash.first.click()  # open the folder
    d1.select("Deleted entry", saved[0])
    d1.click("Restore")
    wait_until(lambda: saved[0] in MemoryStore(memory_dir).ids(), what="the restore")
    # Every step below waits for the server to have handled the one before, not for time to
    # pass: a memory refresh re-selects the entry and resets "New task" to its task, so the
    # restore's refresh arriving in tab 0 after the typing (on a loaded machine) used to undo
    # the edit ("nothing changed"), and so did the Entry selection's own callback.
    s0 = d0.session
    m0 = s0.panel(MemoryPanel)
    wait_until(
        lambda: saved[0] in m0.catalog and not m0.deleted and idle(s0),
        timeout=90,
        what="tab 0 to show the restore",
    )
    d0.fill("Search", saved[1])  # its id: one row
    wait_until(
        lambda: [r.id for r in m0.page.rows] == [saved[1]] and idle(s0),  # type: ignore[union-attr]
        timeout=90,
        what="tab 0's search to find the entry",
    )
    d0.click(row_label(m0.catalog.get(saved[1])))  # type: ignore[arg-type]
    wait_until(
        lambda: (
            m0.selected is not None
            and m0.selected.id == saved[1]
            and saved[1] in m0.entry_info.content
            and m0.edit_task.value == "lift"
            and idle(s0)
        ),
        timeout=90,
        what="tab 0 to select the entry",
    )
    d0.fill("New task", "lift the mug")
    wait_until(lambda: m0.edit_task.value == "lift the mug", timeout=90, what="the typed task")
    d0.click("Save edit (new revision)")
    wait_until(
        lambda: MemoryStore(memory_dir).get(saved[1]).task == "lift the mug",
        timeout=120,
        what="the edit",
    )
    assert MemoryStore(memory_dir).get(saved[1]).revision == 2
    for d in drivers:
        d.wait_text(f"{n0 + 2} entries")
        wait_until(
            lambda d=d: (
                getattr(d.session.panel(MemoryPanel).catalog.get(saved[1]), "task", None)
                == "lift the mug"
            ),
            what="the edited task in every tab",
        )
    d1.shot("memory-after-edit-and-restore")


def test_read_only_hides_every_control_that_writes(studio: Any, memory_dir: Path) -> None:
    before = sorted(p.name for p in memory_dir.rglob("*"))
    [d] = studio("readonly", read_only=True)
    page = d.page
    try:
        d.tab("Memory")
        assert d.button("Export bundle (download)").is_visible()  # reading is fine
        for tab, names in WRITE_CONTROLS.items():
            d.tab(tab)
            for name in names:
                assert (
                    page.get_by_role("button", name=name, exact=True).filter(visible=True).count()
                    == 0
                ), (tab, name)
        d.tab("Memory")
        d.shot("memory")
    finally:
        page.close()
        d.app.stop()  # the store is compared once the server is done with it
    assert sorted(p.name for p in memory_dir.rglob("*")) == before


def test_a_corrupt_scene_upload_is_reported_and_the_server_keeps_serving(
    studio: Any, tmp_path: Path, real_view_npy: Path
) -> None:
    [d] = studio("corrupt-scene")
    app = d.app
    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1 2\n")
    d.upload("Upload a cloud", bad)
    d.wait_text("Could not load the file")
    d.shot("refused")
    assert d.session.scene is None
    with urllib.request.urlopen(app.url, timeout=10) as resp:
        assert resp.status == 200
    # The same tab still works: a real captured cloud uploads fine.
    d.upload("Upload a cloud", real_view_npy)
    wait_until(lambda: d.session.scene is not None, what="the good upload to load")
    assert len(d.session.scene.cloud) > 1000
