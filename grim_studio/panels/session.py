"""The state of one browser tab, and the one decorator every GUI callback goes through.

A :class:`ClientSession` owns everything one tab has loaded or computed (scene, target
object, features, query, alignment, grasps, demonstration) and the panels that show it. viser
runs ``def`` callbacks on a thread pool; :meth:`ClientSession.callback` makes every callback of
a tab run one at a time under the session's lock, and turns any exception into a notification
in that tab and a log line -- a failing callback never takes the server down.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
import viser

from grim.errors import (
    BundleError,
    FeatureMismatchError,
    GrimError,
    InputError,
    LoadError,
    MemoryStoreError,
    ModelUnavailableError,
    PipelineError,
)
from grim.types import FeatureCloud, RGBDView

if TYPE_CHECKING:
    from grim_studio.app import StudioApp

log = logging.getLogger("grim_studio")

F = TypeVar("F", bound=Callable[..., Any])

_ERROR_TITLES: tuple[tuple[type[GrimError], str], ...] = (
    (LoadError, "Could not load the file"),
    (BundleError, "Bundle refused"),
    (MemoryStoreError, "Memory store problem"),
    (FeatureMismatchError, "Features do not match"),
    (ModelUnavailableError, "Model unavailable"),
    (PipelineError, "GRIM could not run"),
    (InputError, "Invalid input"),
)


def setv(handle: Any, value: Any) -> None:
    """Set a viser GUI handle's ``value`` (viser's setter takes more types than its getter
    returns, which mypy cannot express; this is the one place that hides it)."""
    handle.value = value


def error_title(exc: BaseException) -> str:
    """A short notification title for an exception."""
    for cls, title in _ERROR_TITLES:
        if isinstance(exc, cls):
            return title
    if isinstance(exc, GrimError):
        return "GRIM error"
    return "Internal error"


def error_body(exc: BaseException) -> str:
    """The notification text: GRIM's own message, or the exception type and text for a bug."""
    if isinstance(exc, GrimError):
        return str(exc)
    return f"{type(exc).__name__}: {exc} (details are in the server log)"


def guard(fn: F, *, lock: threading.RLock, notify: Callable[[str, str], None], what: str = "") -> F:
    """Wrap a GUI callback: run it under ``lock``; on an exception log it and ``notify(title,
    body)`` instead of raising (the exception never reaches viser's thread pool)."""
    name = what or getattr(fn, "__qualname__", repr(fn))

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            with lock:
                return fn(*args, **kwargs)
        except GrimError as exc:
            log.warning("%s: %s: %s", name, type(exc).__name__, exc)
            notify(error_title(exc), error_body(exc))
        except Exception as exc:
            log.exception("callback %s failed", name)
            notify(error_title(exc), error_body(exc))
        return None

    return wrapper  # type: ignore[return-value]


@dataclass
class SceneState:
    """What the scene panel loaded and what the user picked as the target object.

    Attributes:
        cloud: the whole scene cloud, in the scene (= viewer world) frame.
        name: a label (file name, example name).
        object_index: ``(M,)`` indices of the target object's points in ``cloud`` (all points
            until the user picks an object).
        labels: ``(N,)`` cluster label per point after segmentation (``-1`` = plane / noise),
            or ``None``.
        featurized: the target object with per-point features (``None`` until featurized).
        views: the RGB-D views the cloud came from (features are lifted from them), or ``()``.
    """

    cloud: FeatureCloud
    name: str
    object_index: np.ndarray
    labels: np.ndarray | None = None
    featurized: FeatureCloud | None = None
    views: tuple[RGBDView, ...] = ()

    @property
    def object_cloud(self) -> FeatureCloud:
        """The target object (a subset of the scene cloud, scene frame)."""
        if len(self.object_index) == len(self.cloud):
            return self.cloud
        return self.cloud.subset(self.object_index)


class ClientSession:
    """Everything one browser tab has: its state, its panels and its callbacks.

    Attributes:
        app: the :class:`~grim_studio.app.StudioApp`.
        client: the viser client handle of the tab.
        lock: held while any callback of this tab runs.
        scene: the loaded scene (:class:`SceneState`) or ``None``.
        query: the query panel's results (see :mod:`grim_studio.panels.query`) or ``None``.
        ready: ``True`` once the panels are built.
    """

    def __init__(self, app: StudioApp, client: viser.ClientHandle) -> None:
        self.app = app
        self.client = client
        self.lock = threading.RLock()
        self.scene: SceneState | None = None
        self.query: Any = None
        self.ready = False
        self.closed = False
        self.notifications: list[tuple[str, str]] = []
        self._cloud_uploads: dict[str, int] = {}
        self._click_cb: Callable[..., Any] | None = None

    @property
    def read_only(self) -> bool:
        return self.app.config.read_only

    # ---- building ------------------------------------------------------------------------

    def build(self) -> None:
        """Build the panels of this tab and load the configured scene."""
        from grim_studio.panels.alignment import AlignmentPanel
        from grim_studio.panels.bundles import BundlesPanel
        from grim_studio.panels.demo import DemoPanel
        from grim_studio.panels.features import FeaturesPanel
        from grim_studio.panels.grasps import GraspsPanel
        from grim_studio.panels.memory import MemoryPanel
        from grim_studio.panels.memory_view import MemoryView
        from grim_studio.panels.query import QueryPanel
        from grim_studio.panels.scene import ScenePanel

        gui = self.client.gui
        client = self.client
        self.memory_view = MemoryView(self)
        with client.atomic():
            self.status = gui.add_markdown(self._status_text())
            tabs = gui.add_tab_group()
            with tabs.add_tab("Scene"):
                self.scene_panel = ScenePanel(self)
            with tabs.add_tab("Memory"):
                self.memory_panel = MemoryPanel(self)
            with tabs.add_tab("Features"):
                self.features_panel = FeaturesPanel(self)
            with tabs.add_tab("Query"):
                self.query_panel = QueryPanel(self)
            with tabs.add_tab("Align"):
                self.alignment_panel = AlignmentPanel(self)
            with tabs.add_tab("Grasps"):
                self.grasps_panel = GraspsPanel(self)
            with tabs.add_tab("Teach"):
                self.demo_panel = DemoPanel(self)
            with tabs.add_tab("Bundles"):
                self.bundles_panel = BundlesPanel(self)
            self.tabs = tabs
        if self.app.config.scene is not None:
            with self.lock:
                try:
                    self.scene_panel.load_path(self.app.config.scene)
                except GrimError as exc:
                    self.notify_error(error_title(exc), error_body(exc))
        self.ready = True

    def close(self) -> None:
        """Stop background work of this tab (called on disconnect and server stop)."""
        self.closed = True
        panel = getattr(self, "alignment_panel", None)
        if panel is not None:
            panel.stop_playing()

    # ---- callbacks, notifications ----------------------------------------------------------

    def callback(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """Decorator for every GUI callback of this tab (see :func:`guard`)."""
        return guard(fn, lock=self.lock, notify=self.notify_error)

    def notify(
        self, title: str, body: str, *, color: Any = "blue", seconds: float | None = 6.0
    ) -> None:
        """Show a notification in this tab (kept in :attr:`notifications` for tests)."""
        self.notifications.append((title, body))
        self.client.add_notification(title, body, color=color, auto_close_seconds=seconds)

    def notify_error(self, title: str, body: str) -> None:
        self.notifications.append((title, body))
        try:
            self.client.add_notification(title, body, color="red", auto_close_seconds=None)
        except Exception:  # the tab may be gone
            log.exception("could not show a notification")

    @contextmanager
    def busy(self, title: str, body: str = "") -> Iterator[None]:
        """Show a loading notification while a long step runs."""
        handle = self.client.add_notification(
            title, body or "please wait", loading=True, with_close_button=False
        )
        try:
            yield
        finally:
            handle.remove()

    # ---- scene clicks (routed to the panel that armed a click mode) -------------------------

    def update_click_mode(self) -> None:
        """Listen to scene clicks only while a panel has armed a click mode."""
        want = self.demo_panel.armed or self.scene_panel.picking
        if want and self._click_cb is None:
            self._click_cb = self.callback(self._on_scene_click)
            self.client.scene.on_click()(self._click_cb)
        elif not want and self._click_cb is not None:
            self.client.scene.remove_click_callback(self._click_cb)
            self._click_cb = None

    def _on_scene_click(self, event: viser.SceneClickEvent) -> None:
        if self.demo_panel.armed:
            self.demo_panel.handle_click(event)
        elif self.scene_panel.picking:
            self.scene_panel.handle_click(event)

    def pick_tolerance(self, pixels: float = 6.0) -> float:
        """Angle of a few pixels in this tab's camera (the click-ray tolerance)."""
        from grim_studio.draw import pixel_tolerance_rad

        cam = self.client.camera
        return pixel_tolerance_rad(cam.fov, cam.image_height, pixels)

    # ---- drawing helpers ------------------------------------------------------------------

    def add_cloud(
        self, name: str, points: np.ndarray, colors: np.ndarray, **kwargs: Any
    ) -> viser.PointCloudHandle:
        """Send a point cloud to this tab (counted: stepping must never re-send a cloud)."""
        self._cloud_uploads[name] = self._cloud_uploads.get(name, 0) + 1
        return self.client.scene.add_point_cloud(name, points, colors, **kwargs)

    def cloud_uploads(self, name: str) -> int:
        """How many times cloud node ``name`` was sent to this tab."""
        return self._cloud_uploads.get(name, 0)

    def record_time(self, name: str, seconds: float) -> None:
        self.app.timings.add(name, seconds)

    @contextmanager
    def timed(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.record_time(name, time.perf_counter() - t0)

    # ---- cross-panel events ---------------------------------------------------------------

    def _status_text(self) -> str:
        parts = []
        if self.scene is None:
            parts.append("**Scene:** none (load one in *Scene*)")
        else:
            n_obj = len(self.scene.object_index)
            parts.append(
                f"**Scene:** {self.scene.name} · {len(self.scene.cloud):,} pts · object {n_obj:,} pts"
            )
        if self.read_only:
            parts.append("read-only")
        return " · ".join(parts)

    def refresh_status(self) -> None:
        self.status.content = self._status_text()

    def scene_changed(self) -> None:
        """The scene or the target object changed: drop everything computed from it."""
        self.query = None
        self.refresh_status()
        self.features_panel.scene_changed()
        self.query_panel.scene_changed()
        self.alignment_panel.clear()
        self.grasps_panel.clear()
        self.demo_panel.scene_changed()

    def suggest_tasks(self, tasks: tuple[str, ...], description: str = "") -> None:
        """An example scene suggests tasks: fill the query (and demo) task when empty."""
        self.query_panel.suggest(tasks, description)
        if tasks and not self.demo_panel.task.value.strip():
            setv(self.demo_panel.task, tasks[0])

    def memory_changed(self) -> None:
        """The memory store changed (this tab, another tab or another process)."""
        if self.closed or not self.ready:
            return
        self.callback(self._memory_changed)()

    def _memory_changed(self) -> None:
        self.memory_panel.refresh()
        self.bundles_panel.refresh()
        self.demo_panel.refresh()
