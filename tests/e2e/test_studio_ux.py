"""The studio as a new user meets it (issue 13), in a real headless Chromium: the first run
(the loaded example in its dropdown, a "next step" line, buttons that cannot run twice, scores
that say their range), overlays scoped to the tab in use, and a scene change that clears the
old query's drawings and task (one query per test: queries are the slow part)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from playwright.sync_api import expect

from grim.memory import MemoryStore
from grim_studio.panels.alignment import AlignmentPanel
from grim_studio.panels.bundles import BundlesPanel
from grim_studio.panels.demo import DemoPanel
from grim_studio.panels.features import FeaturesPanel
from grim_studio.panels.grasps import GraspsPanel
from grim_studio.panels.query import QueryPanel
from grim_studio.panels.scene import ScenePanel
from grim_studio.panels.services import PCA
from grim_studio.panels.session import TABS

from .conftest import EXAMPLE
from .driver import StudioDriver, idle, wait_until

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

OTHER = "hammer_and_wrench"
"""A second example scene (its first suggested task is *hammer*)."""
QUERY_PREFIXES = ("/memory", "/grasps")
TEACH_PREFIX = "/demo"


def drawn(session: Any, prefix: str, *, visible_only: bool = True) -> list[str]:
    """Scene nodes under ``prefix`` the tab draws (frames viser adds as parents left out);
    with ``visible_only`` only those shown, i.e. the node and all its ancestors visible."""
    handles = dict(session.client.scene._handle_from_node_name)
    out = []
    for name, handle in handles.items():
        if not name.startswith(prefix) or type(handle).__name__ == "FrameHandle":
            continue
        parts = name.split("/")
        chain = ["/".join(parts[:i]) for i in range(2, len(parts) + 1)]
        if visible_only and not all(handles[a].visible for a in chain if a in handles):
            continue
        out.append(name)
    return sorted(out)


def run_query(d: StudioDriver) -> None:
    """Press *Run query* in the browser: it is disabled while the query runs, then enabled."""
    s = d.session
    grasps = s.panel(GraspsPanel)
    d.tab("Query")
    d.click("Run query")
    expect(d.button("Run query")).to_be_disabled(timeout=60_000)
    wait_until(
        lambda: s.query is not None and grasps.shown_query is s.query and idle(s),
        timeout=240,
        what="the query to be drawn",
    )
    expect(d.button("Run query")).to_be_enabled(timeout=30_000)


def place_teach_gripper(d: StudioDriver) -> DemoPanel:
    """Arm the Teach click mode in the browser, then place the gripper on an object point (what
    a click does; the click itself is covered by test_studio_flow)."""
    s = d.session
    demo = s.panel(DemoPanel)
    d.tab("Teach")
    d.click("Click on the object to place a gripper")
    wait_until(lambda: demo.armed, what="click mode")
    centre = s.scene.object_cloud.points.mean(axis=0)
    s.callback(demo.place_at)(0, centre + np.array([0.0, -0.5, 0.3]))
    s.callback(demo.set_armed)(False)
    assert demo.pose is not None
    return demo


def test_first_run_shows_the_example_guides_each_step_and_saves_once(
    studio: Any, examples_dir: Path, memory_dir: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="grim_studio")
    [d] = studio("ux-first", scene=examples_dir / EXAMPLE)
    s, page = d.session, d.page
    cid = s.client.client_id

    def logged(text: str) -> bool:
        return any(f"client {cid}: {text}" in r.getMessage() for r in caplog.records)

    # every tab's label sits on one row of the panel, in the order of GRIM's steps
    labels = page.get_by_role("tab")
    expect(labels).to_have_count(len(TABS))
    assert [t.strip() for t in labels.all_inner_texts()] == [t.title for t in TABS]
    boxes = [labels.nth(k).bounding_box() for k in range(len(TABS))]
    assert len({round(b["y"]) for b in boxes if b}) == 1, boxes  # eight labels wrapped onto two
    # the Example dropdown names the loaded example, in the browser too
    assert s.scene is not None and s.panel(ScenePanel).example.value == EXAMPLE
    combo = page.get_by_role("combobox", name="Example").filter(visible=True).first
    wait_until(lambda: combo.input_value() == EXAMPLE, what="the dropdown to show the example")
    # the next-step line follows the user: scene -> query -> grasps -> teach -> saved
    d.wait_text("type a task in the Query tab and press Run query")
    run_query(d)
    assert logged(f"ran the query 'drink' on {EXAMPLE}"), caplog.text
    d.wait_text("look at the grasps in the Grasps tab")

    grasps = s.panel(GraspsPanel)
    d.tab("Grasps")
    d.select("Colour by", "S_task")
    wait_until(lambda: grasps.score.value == "S_task" and idle(s), what="the Grasps tab in use")
    d.wait_text("if no grasp suits the task, teach one in the Teach tab")
    # every score says its range: S_final in [-0.95, 1.95], S_task in [-1, 2], S_geo in [0, 1]
    for text in (grasps.info.content, grasps.table.content):
        assert "−0.95 to 1.95" in text and "−1 to 2" in text and "0 to 1" in text, text
    assert "−1 to 2" in grasps.colorbar.content  # coloured by S_task now
    d.wait_text("from −0.95 to 1.95")
    # the candidate detail reads as words, not field dumps
    s.callback(grasps.inspect)(0)
    d.wait_text("antipodal contacts")
    detail = grasps.clicked_info.content
    assert "points between the fingers" in detail and "kind:" in detail, detail
    assert "points_between" not in detail and "kind 0" not in detail, detail

    demo = place_teach_gripper(d)
    d.wait_text("then press Save as new entry")
    n_before = len(MemoryStore(memory_dir).ids())
    d.fill("Object name", "mug")
    wait_until(lambda: demo.object_name.value == "mug", what="the object name")
    # a double click saves once: the second click finds nothing changed
    d.button("Save as new entry").dblclick()
    wait_until(lambda: demo.saved, timeout=120, what="the save")
    d.sync()  # the browser's second click has reached the server ...
    wait_until(lambda: idle(s), what="the second click to be handled")  # ... and ran
    assert len(MemoryStore(memory_dir).ids()) == n_before + 1
    assert len(demo.saved) == 1
    assert logged(f"saved a new entry {demo.saved[0].id}"), caplog.text
    expect(d.button("Save as new entry")).to_be_disabled(timeout=30_000)
    d.wait_text(f"saved {demo.saved[0].id}")
    d.shot("saved-once")
    # something changes (the width): Save is offered again
    d.slider("Width (m)").focus()
    d.slider("Width (m)").press("ArrowLeft")
    expect(d.button("Save as new entry")).to_be_enabled(timeout=30_000)


def test_overlays_show_in_their_tabs_and_a_scene_change_clears_them(
    studio: Any, examples_dir: Path
) -> None:
    [d] = studio("ux-tabs", scene=examples_dir / EXAMPLE)
    s = d.session
    query_panel = s.panel(QueryPanel)
    d.tab("Query")
    d.fill("Task", "pour water from the mug")
    wait_until(lambda: query_panel.task.value == "pour water from the mug", what="the typed task")
    run_query(d)
    assert drawn(s, "/grasps") and drawn(s, "/memory")  # the Query tab shows the answer
    demo = place_teach_gripper(d)
    # the Teach tab offers the short task the memory files entries under, and says why
    wait_until(lambda: d.field("Task").input_value() == "pour", what="the short task in Teach")
    d.wait_text("from your query “pour water from the mug”")
    width = float(demo.width.value)
    align, features = s.panel(AlignmentPanel), s.panel(FeaturesPanel)
    grasps, bundles = s.panel(GraspsPanel), s.panel(BundlesPanel)

    def shown() -> tuple[bool, bool, bool]:
        return bool(drawn(s, "/grasps")), bool(drawn(s, "/memory")), bool(drawn(s, "/demo"))

    # Teach: its gripper and gizmo only
    wait_until(lambda: idle(s), what="the Teach tab in use")
    assert shown() == (False, False, True), drawn(s, "/")
    d.sync()
    d.shot("teach")
    # Align: the memory cloud it steps, nothing of Grasps or Teach -- as soon as its label is
    # clicked (the page tells the server which tab it opened), and while its controls are used
    d.tab("Align")
    wait_until(lambda: s.active_tab == "Align" and idle(s), what="the page to report Align")
    assert shown() == (False, True, False), drawn(s, "/")
    thumb = d.slider("Candidate (by cost)")
    thumb.focus()
    thumb.press("ArrowRight")
    wait_until(lambda: int(align.coarse.value) == 1 and idle(s), what="the Align tab in use")
    assert shown() == (False, True, False), drawn(s, "/")
    d.sync()
    d.shot("align")
    # Align's Features folder: the two clouds it colours
    d.select("Colour by", "PCA features")
    wait_until(lambda: features.mode_value == PCA and idle(s), what="the Features folder in use")
    assert shown() == (False, True, False), drawn(s, "/")
    # Memory, whose search picks what its Bundles folder exports: no overlay at all
    d.tab("Memory")
    wait_until(lambda: s.active_tab == "Memory" and idle(s), what="the page to report Memory")
    assert shown() == (False, False, False), drawn(s, "/")
    obj = sorted(bundles.catalog.object_names.tolist())[0]
    d.fill("Object contains", obj)
    wait_until(lambda: bundles.query.object_contains == obj and idle(s), what="Memory in use")
    assert shown() == (False, False, False), drawn(s, "/")
    n = len(bundles.catalog.search(bundles.query))
    d.wait_text(f"Export: {n:,} of {len(bundles.catalog):,} entries")
    # back in Grasps the grippers return (with the memory cloud); back in Teach its gripper.
    # Alt+Shift+G opens Grasps from the keyboard (each tab is a command of the palette)
    d.page.evaluate("document.activeElement.blur()")  # hotkeys are off while typing in a field
    d.page.keyboard.press("Alt+Shift+G")
    expect(d.page.get_by_role("tab", name="Grasps")).to_have_attribute("aria-selected", "true")
    wait_until(lambda: s.active_tab == "Grasps" and idle(s), what="the Grasps tab in use")
    assert shown() == (True, True, False), drawn(s, "/")
    d.select("Colour by", "S_geo")
    wait_until(lambda: grasps.score.value == "S_geo" and idle(s), what="the Grasps tab in use")
    assert shown() == (True, True, False), drawn(s, "/")
    # all of them: arming the Teach click mode did not switch the candidates off for good
    assert any(n.startswith("/grasps/candidates/") for n in drawn(s, "/grasps")), drawn(s, "/")
    d.sync()
    d.shot("grasps")
    d.tab("Teach")
    d.slider("Width (m)").focus()
    d.slider("Width (m)").press("ArrowLeft")
    wait_until(lambda: demo.width.value < width and idle(s), what="the Teach tab in use again")
    assert shown() == (False, False, True), drawn(s, "/")
    assert demo.pose is not None

    # another scene: every drawing of the old query is gone, and so is its task
    d.tab("Scene")
    d.select("Example", OTHER)
    d.click("Load example")
    wait_until(lambda: s.scene is not None and s.scene.name == OTHER and idle(s), timeout=90,
               what="the other example")  # fmt: skip
    for prefix in (*QUERY_PREFIXES, TEACH_PREFIX):
        assert drawn(s, prefix, visible_only=False) == [], prefix
    assert s.query is None
    # the task is the new scene's first suggestion, in both task fields
    assert query_panel.task.value == "hammer" and demo.task.value == "hammer"
    d.tab("Query")
    wait_until(lambda: d.field("Task").input_value() == "hammer", what="the task in the page")
    d.sync()
    d.shot("other-scene")
