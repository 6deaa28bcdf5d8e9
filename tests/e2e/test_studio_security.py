"""Issue 12 in a real browser: a studio that requires a token still opens from its printed URL."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from .driver import wait_until

pytestmark = pytest.mark.e2e


def test_the_token_url_opens_the_studio_and_the_bare_address_is_refused(
    studio: Any, browser: Any
) -> None:
    (d,) = studio("token", token="e2e-secret")
    assert d.app.url.endswith("/?token=e2e-secret")
    assert d.session is not None  # the page's WebSocket got in (it carries the cookie)
    browser.clear_cookies()  # the shared profile now holds this studio's token cookie
    page = browser.new_page()
    try:
        response = page.goto(f"http://127.0.0.1:{d.app.port}/")
        assert response is not None and response.status == 403
    finally:
        page.close()


def test_a_path_outside_the_allowed_folders_is_refused_in_the_browser(studio: Any) -> None:
    (d,) = studio("outside-path")
    d.tab("Scene")
    d.fill("Path", "/etc/passwd")
    d.click("Load path")
    d.wait_text("not inside an allowed folder")
    assert d.session.scene is None


def test_an_upload_over_the_limit_is_refused_before_it_is_buffered(
    studio: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import grim_studio.panels.scene as scene

    monkeypatch.setattr(scene, "MAX_UPLOAD_BYTES", 10_000)
    (d,) = studio("big-upload")
    big = tmp_path / "big.npy"
    np.save(big, np.random.default_rng(0).normal(size=(2000, 3)))  # 48 kB
    d.tab("Scene")
    d.upload("Upload a cloud", big)
    wait_until(lambda: any(t == "Upload refused" for t, _ in d.session.notifications), 60)
    body = next(b for t, b in d.session.notifications if t == "Upload refused")
    assert "48.1 kB is over the 10.0 kB limit" in body
    assert d.session.client.gui._current_file_upload_states == {}  # nothing kept
    d.sync()  # a round trip after the browser's last chunk: had it been kept, it would show
    assert d.session.scene is None


def test_a_bundle_upload_over_the_limit_is_refused_before_it_is_buffered(
    studio: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import grim_studio.panels.bundles as bundles

    monkeypatch.setattr(bundles, "MAX_BUNDLE_UPLOAD_BYTES", 10_000)
    (d,) = studio("big-bundle")
    before = d.session.panel(bundles.BundlesPanel).services.memory.read(lambda s: s.ids())
    big = tmp_path / "big.zip"
    big.write_bytes(bytes(30_000))
    d.tab("Memory")  # the Bundles folder
    d.upload("Import a bundle", big)
    wait_until(lambda: any(t == "Upload refused" for t, _ in d.session.notifications), 60)
    body = next(b for t, b in d.session.notifications if t == "Upload refused")
    assert "30.0 kB is over the 10.0 kB limit" in body
    assert d.session.client.gui._current_file_upload_states == {}  # nothing kept
    d.wait_text("too large")
    assert d.session.panel(bundles.BundlesPanel).services.memory.read(lambda s: s.ids()) == before
