"""The studio logs who connects and what each client does (issue 13): a real server, a real
WebSocket client speaking viser's protocol (button clicks, a file upload), and the log lines at
INFO with the client's id."""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgspec
import pytest
import viser
from fixtures.memory import make_entry
from viser import _messages
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from grim.memory import MemoryStore, export_bundle
from grim_studio.app import StudioApp, create_app
from grim_studio.panels.bundles import BundlesPanel
from grim_studio.panels.memory import MemoryPanel
from grim_studio.panels.scene import ScenePanel

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples" / "scenes"
SCENE = "mug_and_bowl"
PROTOCOL = f"viser-v{viser.__version__}"


def wait_for(pred: Callable[[], Any], what: str, timeout: float = 60.0) -> Any:
    """Poll ``pred`` until it is truthy; fail naming ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not (value := pred()):
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)
    return value


class Client:
    """A WebSocket client of the studio that sends what a browser sends (and reads, unread,
    everything the server sends)."""

    def __init__(self, app: StudioApp) -> None:
        self.ws: ClientConnection = connect(
            f"ws://127.0.0.1:{app.port}/",
            subprotocols=[PROTOCOL],  # type: ignore[list-item]
            open_timeout=10,
            max_size=None,
        )
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()
        # viser counts a client as connected on its first camera report, as a page sends it
        self.send(
            _messages.ViewerCameraMessage(
                (1.0, 0.0, 0.0, 0.0), (0.5, -0.5, 0.5), 1.0, 0.01, 100.0, 900, 1400,
                (0.0, 0.0, 0.0), (0.0, 0.0, 1.0),
            )
        )  # fmt: skip

    def _drain(self) -> None:
        try:
            for _ in self.ws:
                pass
        except ConnectionClosed:
            pass

    def send(self, message: Any) -> None:
        self.ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def click(self, button: Any) -> None:
        self.send(_messages.GuiUpdateMessage(button._impl.uuid, {"value": True}))

    def set(self, handle: Any, value: Any) -> None:
        self.send(_messages.GuiUpdateMessage(handle._impl.uuid, {"value": value}))

    def upload(self, button: Any, name: str, content: bytes) -> None:
        transfer = str(uuid.uuid4())
        src = button._impl.uuid
        self.send(
            _messages.FileTransferStartUpload(
                src, transfer, name, "application/zip", 1, len(content)
            )
        )
        self.send(_messages.FileTransferPart(src, transfer, 0, content))

    def close(self) -> None:
        self.ws.close()
        self._reader.join(timeout=10)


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
