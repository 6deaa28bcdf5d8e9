"""A dropped connection does not reset the tab (issue 13): the server closes the page's WebSocket
(viser's supported way to force a reconnect), the page reconnects as a new viser client, and
the new session gets back the scene, the query, the memory tab's search, selection and shown
entry, the fields the user typed and the open tab, says so in the page and in the log; the state comes back
once (another page of the same browser then starts afresh)."""

from __future__ import annotations

import logging
from typing import Any

import pytest
from playwright.sync_api import expect

from grim_studio.panels.demo import DemoPanel
from grim_studio.panels.memory import MemoryPanel, row_label
from grim_studio.panels.query import QueryPanel
from grim_studio.panels.session import TABS

from .conftest import EXAMPLE
from .driver import StudioDriver, idle, wait_until
from .test_studio_ux import run_query

pytestmark = [pytest.mark.e2e, pytest.mark.slow]


def test_a_dropped_connection_gives_the_tab_back_its_state(
    studio: Any, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="grim_studio")
    [d] = studio("reconnect")
    s = d.session
    app = d.app
    wait_until(lambda: s.resume_key is not None, what="the page to get its resume key")
    d.select("Example", EXAMPLE)
    d.click("Load example")
    wait_until(lambda: s.scene is not None and idle(s), timeout=90, what="the example to load")
    d.tab("Query")
    d.fill("Task", "pour")
    wait_until(lambda: s.panel(QueryPanel).task.value == "pour", what="the task text")
    run_query(d)
    d.tab("Teach")
    d.fill("Object name", "coffee mug")
    wait_until(lambda: s.panel(DemoPanel).object_name.value == "coffee mug", what="the name")
    d.tab("Memory")
    memory = s.panel(MemoryPanel)
    d.fill("Search", "mug")
    wait_until(
        lambda: memory.page is not None and "mug-pour" in [r.id for r in memory.page.rows],
        what="the search",
    )
    d.click(row_label(memory.catalog.get("mug-pour")))  # type: ignore[arg-type]
    wait_until(lambda: memory.selected_id == "mug-pour" and idle(s), what="the selection")
    d.click("Show beside the scene")
    wait_until(lambda: memory.shown_id == "mug-pour" and idle(s), what="the entry shown")
    scene, query = s.scene, s.query
    old = s.client.client_id

    # ---- the server drops the connection; the page reconnects by itself ------------------
    app.server._websock_server.disconnect_all_clients()
    new = app.wait_for_session(timeout=120, exclude=(old,))
    wait_until(lambda: new.restored is not None, timeout=120, what="the state to come back")
    d.session = new
    assert new.client.client_id != old and old not in app.sessions()
    assert new.scene is scene and new.query is query  # the same records, nothing recomputed
    assert new.panel(QueryPanel).task.value == "pour"
    assert new.panel(DemoPanel).object_name.value == "coffee mug"
    m = new.panel(MemoryPanel)
    assert m.search.text.value == "mug" and m.selected_id == "mug-pour"
    assert m.shown_id == "mug-pour" and new.memory_view.entry.id == "mug-pour"
    assert any(t == "Session restored" for t, _ in new.notifications)
    d.wait_text("Session restored")
    # the page opens on the tab that was in use (the first one is Scene), without a click
    assert new.active_tab == "Memory" != TABS[0].title
    expect(d.page.get_by_role("tab", name="Memory")).to_have_attribute(
        "aria-selected", "true", timeout=60_000
    )
    d.wait_text("mug · pour — mug-pour")  # its row, in the restored search
    d.sync()
    d.shot("restored")
    lines = [r.getMessage() for r in caplog.records if "reconnected: restored" in r.getMessage()]
    assert lines and lines[-1].startswith(f"client {new.client.client_id} reconnected")
    assert new.resume_key is not None and all(
        new.resume_key not in r.getMessage() for r in caplog.records
    )

    # ---- the state came back once: another page of the same browser starts afresh --------
    other = StudioDriver(d.page.context.new_page(), app, d.artifacts, "reconnect-other")
    try:
        other.open()
        wait_until(lambda: other.session.resume_key is not None, what="the other page's key")
        assert other.session.resume_key == new.resume_key  # same browser storage
        assert other.session.restored is None and other.session.scene is not scene
    finally:
        other.page.close()
