"""The studio logs who connects and what each client does (issue 13): a real server, a real
WebSocket client speaking viser's protocol (button clicks, a file upload), and the log lines at
INFO with the client's id."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fixtures.memory import make_entry
from fixtures.studio_client import Client, wait_for

from grim.memory import MemoryStore, export_bundle
from grim_studio.app import StudioApp, create_app
from grim_studio.panels.bundles import BundlesPanel
from grim_studio.panels.memory import MemoryPanel
from grim_studio.panels.scene import ScenePanel

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples" / "scenes"
SCENE = "mug_and_bowl"


@pytest.fixture
def app(tmp_path: Path) -> Iterator[StudioApp]:
    store = MemoryStore(tmp_path / "mem")
    for seed in range(2):
        store.add(make_entry(seed))
    studio = create_app(
        tmp_path / "mem",
        port=0,
        examples_dir=EXAMPLES,
        max_display_points=5000,
        poll_interval_s=0.2,
    )
    yield studio
    studio.stop()


def test_connects_actions_and_disconnects_are_logged_with_the_client_id(
    app: StudioApp, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="grim_studio")

    def logged(text: str) -> list[logging.LogRecord]:
        return [
            r
            for r in caplog.records
            if r.levelno == logging.INFO and text in r.getMessage() and r.name.startswith("grim_")
        ]

    client = Client(app)
    s = app.wait_for_session(timeout=60)
    cid = s.client.client_id
    wait_for(lambda: logged(f"client {cid} connected"), "the connect line")

    scene_panel = s.panel(ScenePanel)
    client.set(scene_panel.example, SCENE)
    wait_for(lambda: scene_panel.example.value == SCENE, "the example choice")
    client.click(scene_panel.load_example)
    [load] = wait_for(lambda: logged(f"client {cid}: loaded the scene {SCENE}"), "the load line")
    assert load.name == "grim_studio.panels.scene"

    memory = s.panel(MemoryPanel)
    victim = memory.selected_summary().id
    client.click(memory.delete_button)
    wait_for(lambda: logged(f"client {cid}: deleted {victim}"), "the delete line")
    wait_for(lambda: memory.deleted == [victim], "the trash to list it")
    client.click(memory.restore_button)
    wait_for(lambda: logged(f"client {cid}: restored {victim}"), "the restore line")

    bundles = s.panel(BundlesPanel)
    wait_for(lambda: not bundles.export_button.disabled, "the export button")
    client.click(bundles.export_button)
    wait_for(lambda: logged(f"client {cid}: exported 2 entries"), "the export line")
    other = MemoryStore(tmp_path / "other")
    other.add(make_entry(7, entry_id="imported-7", object_name="kettle"))
    bundle = tmp_path / "kettle.zip"
    export_bundle(other, bundle)
    client.upload(bundles.upload, "kettle.zip", bundle.read_bytes())
    wait_for(lambda: logged(f"client {cid}: imported 1 entries from kettle.zip"), "the import")
    client.upload(bundles.upload, "junk.zip", b"PK\x03\x04 not a bundle")
    wait_for(lambda: logged(f"client {cid}: refused the bundle junk.zip"), "the refusal")
    assert "not a bundle" not in caplog.text  # a file's contents are never logged

    client.close()
    wait_for(lambda: logged(f"client {cid} disconnected"), "the disconnect line")
    assert cid not in app.sessions()


def test_parked_states_come_back_once_are_bounded_and_expire(app: StudioApp) -> None:
    from grim_studio.app import PARKED_MAX, PARKED_TTL_S
    from grim_studio.state import ParkedSession

    def parked(age_s: float = 0.0) -> ParkedSession:
        return ParkedSession(None, None, "Memory", {}, time.monotonic() - age_s)

    first = parked()
    app.park("key-0", first)
    assert app.take_parked("key-0") is first
    assert app.take_parked("key-0") is None  # once
    for k in range(PARKED_MAX + 1):
        app.park(f"key-{k}", parked())
    assert app.take_parked("key-0") is None  # the oldest went first
    assert app.take_parked(f"key-{PARKED_MAX}") is not None
    app.park("old", parked(age_s=PARKED_TTL_S + 1))
    assert app.take_parked("old") is None  # expired
