"""Issue 12 in a real browser: a studio that requires a token still opens from its printed URL."""

from __future__ import annotations

from typing import Any

import pytest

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
