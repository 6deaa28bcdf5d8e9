"""End-to-end fixtures: the real studio server, a real headless Debian Chromium driven by
Playwright, the shipped memory and example scenes, and a real captured cloud to upload.

Chromium is ``/usr/bin/chromium`` (or ``$GRIM_CHROMIUM``); it is never downloaded. When it is
missing the tests skip locally and FAIL in CI (``CI=true``). Screenshots of every step go to
``test-artifacts/e2e/``; measured timings to ``test-artifacts/e2e/metrics.json``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "test-artifacts" / "e2e"
CHROMIUM = Path(os.environ.get("GRIM_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
VIEWPORT = {"width": 1400, "height": 900}
DISPLAY_POINTS = 40_000
"""Display budget of the test servers: SwiftShader renders on the CPU, and a 100k-point frame
takes seconds on two shared cores (clicks wait for it); the studio's default is 100k."""
EXAMPLE = "mug_and_bowl"
"""The example scene the flow uses (a mug: its handle for *drink*, its body for *pour*)."""


def subsample(arr: np.ndarray, n: int, seed: int) -> np.ndarray:
    if len(arr) <= n:
        return arr
    idx = np.sort(np.random.default_rng(seed).choice(len(arr), size=n, replace=False))
    return arr[idx]


def in_ci() -> bool:
    return os.environ.get("CI") == "true"


@pytest.fixture(scope="session")
def chromium() -> Path:
    """The system Chromium; skip locally / fail in CI when it is missing."""
    if not (CHROMIUM.is_file() and os.access(CHROMIUM, os.X_OK)):
        msg = f"Chromium is not installed at {CHROMIUM} (Debian: apt-get install chromium)"
        if in_ci():
            pytest.fail(msg + " -- CI must run the browser tests")
        pytest.skip(msg)
    return CHROMIUM


@pytest.fixture(scope="session")
def artifacts() -> Path:
    """``test-artifacts/e2e/``, emptied of the previous run's screenshots."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    for old in ARTIFACTS.glob("*.png"):
        old.unlink()
    return ARTIFACTS


@pytest.fixture(scope="session")
def metrics(artifacts: Path) -> Iterator[dict[str, Any]]:
    """Timings measured by the tests, written to ``metrics.json`` at the end of the session."""
    out: dict[str, Any] = {}
    yield out
    if out:
        (artifacts / "metrics.json").write_text(json.dumps(out, indent=2) + "\n")


@pytest.fixture(scope="session")
def browser(chromium: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """One headless Chromium with a fresh profile for the whole session."""
    from playwright.sync_api import sync_playwright

    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(
            str(profile),
            executable_path=str(chromium),
            headless=True,
            args=CHROMIUM_ARGS,
            viewport=VIEWPORT,  # type: ignore[arg-type]
            accept_downloads=True,
        )
        ctx.set_default_timeout(90_000)  # software rendering on a loaded machine is slow
        try:
            yield ctx
        finally:
            ctx.close()


@pytest.fixture(scope="session")
def models() -> Any:
    """The real default backbone and text encoder, loaded once for the memory and the apps."""
    from grim_studio.app import Models

    m = Models(None, None)
    m.preload()
    return m


@pytest.fixture(scope="session")
def memory_template() -> Path:
    """The shipped default memory (``memory_store/``); tests work on copies of it."""
    root = ROOT / "memory_store"
    if not (root / "store.json").is_file():
        pytest.fail(
            f"the shipped memory {root} is missing (examples/build_default_memory.py builds it)"
        )
    return root


@pytest.fixture
def memory_dir(memory_template: Path, tmp_path: Path) -> Path:
    """A private copy of the session's memory store for one test."""
    import shutil

    dst = tmp_path / "memory"
    shutil.copytree(memory_template, dst)
    return dst


@pytest.fixture(scope="session")
def examples_dir() -> Path:
    """The shipped example scenes (RGB-D frames with intrinsics, pose, object mask)."""
    d = ROOT / "examples" / "scenes"
    if not (d / EXAMPLE / "scene.json").is_file():
        pytest.fail(f"the shipped example scene {d / EXAMPLE} is missing")
    return d


@pytest.fixture
def studio(
    browser: Any,
    memory_dir: Path,
    examples_dir: Path,
    models: Any,
    artifacts: Path,
    tmp_path: Path,
) -> Iterator[Callable[..., list[Any]]]:
    """Start the studio for one test: ``studio(prefix, tabs=1, **create_app options)`` serves
    this test's memory copy and the example scenes (on a free port, with the shared models and
    the test display budget; the test's ``tmp_path`` is an allowed path), opens ``tabs`` pages on it and returns one open ``StudioDriver``
    per page (the server built its panels; ``driver.opened_s`` says how long that took). Pages
    and servers are closed after the test."""
    from grim_studio.app import create_app

    from .driver import StudioDriver

    apps: list[Any] = []
    pages: list[Any] = []

    def start(prefix: str, *, tabs: int = 1, **options: Any) -> list[StudioDriver]:
        kwargs: dict[str, Any] = {
            "port": 0,
            "examples_dir": examples_dir,
            "models": models,
            "max_display_points": DISPLAY_POINTS,
            "allow_paths": (tmp_path,),
            **options,
        }
        app = create_app(memory_dir, **kwargs)
        apps.append(app)
        drivers = []
        for k in range(tabs):
            page = browser.new_page()
            pages.append(page)
            d = StudioDriver(page, app, artifacts, prefix if tabs == 1 else f"{prefix}-{k}")
            d.opened_s = d.open()
            drivers.append(d)
        return drivers

    try:
        yield start
    finally:
        for page in pages:
            page.close()
        for app in apps:
            app.stop()


@pytest.fixture(scope="session")
def real_view_npy(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real captured cloud to upload: view 0 of the TaskGrasp 018 mug scan (xyz + rgb)."""
    view = np.load(shared_data / "taskgrasp/scans/018_mug/0_pc.npy", allow_pickle=False)
    out = tmp_path_factory.mktemp("upload") / "mug_view0.npy"
    np.save(out, subsample(view, 12000, seed=7).astype(np.float64))
    return out
