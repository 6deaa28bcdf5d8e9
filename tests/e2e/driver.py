"""A small driver for the studio in a real browser page: tabs, buttons, fields, sliders,
uploads, screenshots, and 3D clicks at the pixel where a world point projects."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from grim_studio.draw import world_to_pixel
from grim_studio.panels.session import TABS

# The "software WebGL" toast sits in the top-left corner: never click there.
TOAST_BOX = (0, 0, 320, 200)


class StudioDriver:
    def __init__(self, page: Any, app: Any, artifacts: Path, prefix: str) -> None:
        self.page = page
        self.app = app
        self.artifacts = artifacts
        self.prefix = prefix
        self.session: Any = None
        self.opened_s: float | None = None
        """Seconds :meth:`open` took (navigation start to the tab being interactive)."""
        self._shots = 0

    # ---- page ------------------------------------------------------------------------------

    def open(self, timeout: float = 60.0) -> float:
        """Navigate and wait until the studio is interactive; returns the seconds it took
        (navigation start to: the tabs are clickable and the server built this tab's panels)."""
        known = tuple(self.app.sessions())
        t0 = time.perf_counter()
        self.page.goto(self.app.url)
        self.page.get_by_role("tab", name=TABS[0].title).wait_for(timeout=timeout * 1e3)
        self.session = self.app.wait_for_session(timeout=timeout, exclude=known)
        self.page.get_by_role("tab", name=TABS[-1].title).wait_for(timeout=timeout * 1e3)
        return time.perf_counter() - t0

    def tab(self, name: str) -> None:
        self.page.get_by_role("tab", name=name).click()

    def button(self, name: str) -> Any:
        return self.page.get_by_role("button", name=name, exact=True).filter(visible=True).first

    def click(self, name: str) -> None:
        self.button(name).click()

    def field(self, label: str) -> Any:
        """The visible text/number input whose label paragraph reads ``label``."""
        xp = f"xpath=//p[normalize-space()='{label}']/following::input[1]"
        return self.page.locator(xp).filter(visible=True).first

    def fill(self, label: str, text: str) -> None:
        f = self.field(label)
        f.fill(text)
        f.press("Enter")

    def select(self, label: str, option: str) -> None:
        self.page.get_by_role("combobox", name=label).filter(visible=True).first.click()
        self.page.get_by_role("option", name=option, exact=True).click()

    def slider(self, label: str) -> Any:
        xp = f"xpath=//p[normalize-space()='{label}']/following::*[@role='slider'][1]"
        return self.page.locator(xp).filter(visible=True).first

    def upload(self, button_name: str, path: Path) -> None:
        btn = self.page.get_by_role("button", name=button_name, exact=True)
        btn.locator("xpath=preceding-sibling::input[@type='file']").set_input_files(str(path))

    def shot(self, name: str) -> Path:
        self._shots += 1
        path = self.artifacts / f"{self.prefix}-{self._shots:02d}-{name}.png"
        self.page.screenshot(path=str(path))
        return path

    def wait_text(self, text: str, timeout: float = 90.0) -> None:
        self.page.get_by_text(text).filter(visible=True).first.wait_for(timeout=timeout * 1e3)

    # ---- 3D --------------------------------------------------------------------------------

    def set_camera(self, position: np.ndarray, look_at: np.ndarray, timeout: float = 20.0) -> None:
        """Put the tab's camera at ``position`` looking at ``look_at`` (+z up) and wait until
        the browser has rendered with it."""
        cam = self.session.client.camera
        cam.up_direction = (0.0, 0.0, 1.0)
        cam.look_at = np.asarray(look_at, dtype=np.float64)
        cam.position = np.asarray(position, dtype=np.float64)
        cam.look_at = np.asarray(look_at, dtype=np.float64)
        deadline = time.monotonic() + timeout
        while np.linalg.norm(np.asarray(cam.position) - position) > 1e-4:
            if time.monotonic() > deadline:
                raise TimeoutError("the browser did not take the camera pose")
            time.sleep(0.05)
        self.sync()

    def sync(self) -> None:
        """Return once the browser rendered everything sent so far."""
        self.session.client.get_render(64, 64, timeout=120.0)

    def pixel_of(self, world_point: np.ndarray) -> tuple[float, float]:
        cam = self.session.client.camera
        uv = world_to_pixel(
            world_point, cam.wxyz, cam.position, cam.fov, cam.image_width, cam.image_height
        )
        if uv is None:
            raise AssertionError(f"{world_point} is behind the camera")
        # The canvas fills the viewport; camera pixels may be scaled to it.
        vw, vh = self.page.viewport_size["width"], self.page.viewport_size["height"]
        u = uv[0] * vw / cam.image_width
        v = uv[1] * vh / cam.image_height
        x0, y0, x1, y1 = TOAST_BOX
        if x0 <= u <= x1 and y0 <= v <= y1:
            raise AssertionError(f"pixel ({u:.0f}, {v:.0f}) is under the WebGL toast")
        return u, v

    def click_world(self, world_point: np.ndarray) -> tuple[float, float]:
        u, v = self.pixel_of(world_point)
        self.page.mouse.click(u, v)
        return u, v

    def drag_world(self, start: np.ndarray, end: np.ndarray, steps: int = 12) -> None:
        (u0, v0), (u1, v1) = self.pixel_of(start), self.pixel_of(end)
        m = self.page.mouse
        m.move(u0, v0)
        m.down()
        for k in range(1, steps + 1):
            m.move(u0 + (u1 - u0) * k / steps, v0 + (v1 - v0) * k / steps)
            time.sleep(0.03)
        m.up()


def run_together(*fns: Callable[[], Any], timeout: float = 120.0) -> None:
    """Run ``fns`` on one thread each, released at the same moment; re-raise the first
    exception any of them raised here, in the test's thread."""
    go = threading.Barrier(len(fns))
    errors: list[BaseException] = []

    def run(fn: Callable[[], Any]) -> None:
        try:
            go.wait()
            fn()
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(fn,), daemon=True) for fn in fns]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=timeout)
    if errors:
        raise errors[0]
    if any(t.is_alive() for t in threads):
        pytest.fail(f"a thread was still running after {timeout} s")


def idle(session: Any) -> bool:
    """True when no GUI callback of ``session`` is running (callbacks hold its lock)."""
    if not session.lock.acquire(blocking=False):
        return False
    session.lock.release()
    return True


def wait_until(pred: Callable[[], Any], timeout: float = 60.0, what: str = "condition") -> Any:
    """Poll ``pred`` until it returns something truthy; fail with ``what`` after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)
