"""The state of one browser tab, its panels, and the one decorator every GUI callback goes through.

A :class:`ClientSession` owns everything one tab has loaded or computed (the scene and query
records, the services of :mod:`grim_studio.panels.services`) and builds one panel per entry of
:data:`TABS`. It is the only place that knows the panels: a panel changes a record through the
session (:class:`~grim_studio.panels.base.Services`), and the session tells every panel through
its hooks. viser runs ``def`` callbacks on a thread pool; :meth:`ClientSession.callback` makes
every callback of a tab run one at a time under the session's lock, and turns any exception into
a notification in that tab and a log line -- a failing callback never takes the server down.

viser does not tell the server which tab the browser shows, so the session keeps the tab *in
use* (:attr:`ClientSession.active_tab`): the tab the page opened -- each tab is a command of
viser's palette (Alt+Shift+its letter), and a small watcher sent into the page presses that
command whenever the open tab changes -- or the tab of the last control the user touched. Every
panel hears of it (:meth:`~grim_studio.panels.base.Panel.on_tab_changed`) and shows its 3D
drawings only in the tabs they belong to; the line under the status says what to do next. After
a reconnect the page is sent back to the tab it had open (:meth:`ClientSession.show_tab`).
"""

from __future__ import annotations

import functools
import json
import logging
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, TypeVar

import numpy as np
import viser
from viser._messages import RunJavascriptMessage

from grim.errors import GrimError, InputError
from grim.memory import CatalogQuery
from grim_studio.draw import pixel_tolerance_rad
from grim_studio.panels.alignment import AlignmentPanel
from grim_studio.panels.base import Panel, error_body, error_title, guard
from grim_studio.panels.bundles import BundlesPanel
from grim_studio.panels.demo import DemoPanel
from grim_studio.panels.features import FeaturesPanel
from grim_studio.panels.grasps import GraspsPanel
from grim_studio.panels.memory import MemoryPanel
from grim_studio.panels.memory_view import MemoryView
from grim_studio.panels.query import QueryPanel
from grim_studio.panels.scene import ScenePanel
from grim_studio.panels.services import (
    SceneClicks,
    SceneFeatures,
    SceneView,
    run_grim,
    scene_viewpoint,
)
from grim_studio.state import ParkedSession, QueryResult, SceneState

if TYPE_CHECKING:
    from grim_studio.app import Models, SharedMemory, StudioApp, StudioConfig

log = logging.getLogger(__name__)

_SHOW_TAB_JS = """(() => {
  const until = Date.now() + 60000;
  const pick = () => {
    const tab = [...document.querySelectorAll('[role="tab"]')].find(
      (t) => t.textContent.trim() === TITLE);
    if (tab) {
      if (tab.getAttribute("aria-selected") === "true") return;
      // the tab strip activates a tab on Enter, as for a keyboard user (a press starts a drag)
      tab.focus();
      tab.dispatchEvent(new KeyboardEvent("keydown", {key: "Enter", code: "Enter", bubbles: true}));
    }
    else if (Date.now() < until) setTimeout(pick, 100);
  };
  pick();
})();"""
"""Activates the tab labelled TITLE (a JSON string) once the page draws it (see ``show_tab``)."""

_WATCH_TABS_JS = """(() => {
  window.__grimTabKeys = KEYS;
  if (window.__grimTabWatch) return;  // one watcher per page, across reconnects
  window.__grimTabWatch = true;
  let last = null;
  const report = () => {
    const keys = window.__grimTabKeys;
    const open = [...document.querySelectorAll('[role="tab"][aria-selected="true"]')]
      .map((t) => t.textContent.trim()).find((t) => t in keys);
    if (open === undefined || open === last) return;
    last = open;
    const press = {key: keys[open].toLowerCase(), code: "Key" + keys[open], altKey: true,
                   shiftKey: true, bubbles: true};
    document.documentElement.dispatchEvent(new KeyboardEvent("keydown", press));
    document.documentElement.dispatchEvent(new KeyboardEvent("keyup", press));
  };
  new MutationObserver(report).observe(document.body, {
    subtree: true, childList: true, attributes: true, attributeFilter: ["aria-selected"]});
  report();
})();"""
"""Tells the server which tab the page shows: when the open tab changes, however it changed, it
presses that tab's command hotkey (KEYS: tab label -> letter, as JSON; see ``_add_tab_commands``)."""

TAB_HOTKEY_MODIFIER: Literal["alt+shift"] = "alt+shift"
"""Held with a tab's letter (its :attr:`Tab.key`) to open it; the command palette lists them."""

P = TypeVar("P", bound=Panel)


@dataclass(frozen=True)
class Tab:
    """One tab of the page: its label and the panels it holds, top to bottom. A panel whose
    title is not the tab's sits in a folder of that title."""

    title: str
    panels: tuple[type[Panel], ...]
    key: str
    """The letter that opens it with :data:`TAB_HOTKEY_MODIFIER` (Alt+Shift+C: Scene); never one
    of viser's camera keys (W A S D Q E move the camera while held, whatever the modifiers)."""


TABS: tuple[Tab, ...] = (
    Tab("Scene", (ScenePanel,), "C"),
    Tab("Query", (QueryPanel,), "R"),
    Tab("Align", (FeaturesPanel, AlignmentPanel), "L"),
    Tab("Grasps", (GraspsPanel,), "G"),
    Tab("Teach", (DemoPanel,), "T"),
    Tab("Memory", (MemoryPanel, BundlesPanel), "M"),
)
"""The tabs, in the order of GRIM's steps (the memory last): the session builds one panel of each
class and tells each of every event. Six labels fit on one row of the widest control panel
(eight wrapped onto two): the PCA colouring explains the alignment's feature cost, so it sits in
Align; a bundle exports what the memory search finds, so it sits in Memory."""
TAB_TITLES = tuple(t.title for t in TABS)


class ClientSession:
    """Everything one browser tab has: its records, its services, its panels and its callbacks.

    Attributes:
        app: the :class:`~grim_studio.app.StudioApp`.
        client: the viser client handle of the tab.
        lock: held while any callback of this tab runs.
        panels: the tab's panels, in the order of :data:`TABS`.
        ready: ``True`` once the panels are built.
        notifications: every ``(title, body)`` shown in this tab (for tests).
    """

    def __init__(self, app: StudioApp, client: viser.ClientHandle) -> None:
        self.app = app
        self.client = client
        self.lock = threading.RLock()
        self._scene: SceneState | None = None
        self._query: QueryResult | None = None
        self.panels: tuple[Panel, ...] = ()
        self.ready = False
        self.closed = False
        self.notifications: list[tuple[str, str]] = []
        self._cloud_uploads: dict[str, int] = {}
        self.active_tab: str = TABS[0].title
        """The tab in use: the one the page opened, or whose control was touched last (module doc)."""
        self._building: str | None = None
        self.restored: ParkedSession | None = None
        """What this tab took back from a dropped connection, or ``None`` (a fresh tab)."""
        self.resume_key: str | None = None
        """The browser's key to its parked state (see :meth:`StudioApp.park`), once known."""

    # ---- what panels read ------------------------------------------------------------------

    @property
    def config(self) -> StudioConfig:
        return self.app.config

    @property
    def memory(self) -> SharedMemory:
        return self.app.memory

    @property
    def models(self) -> Models:
        return self.app.models

    @property
    def read_only(self) -> bool:
        return self.app.config.read_only

    @property
    def scene(self) -> SceneState | None:
        """The loaded scene, or ``None``."""
        return self._scene

    @property
    def query(self) -> QueryResult | None:
        """The current query, or ``None``."""
        return self._query

    def panel(self, cls: type[P]) -> P:
        """This tab's panel of class ``cls``."""
        for p in self.panels:
            if isinstance(p, cls):
                return p
        built = [type(p).__name__ for p in self.panels]
        raise KeyError(f"no {cls.__name__} in this tab (its panels: {built})")

    # ---- building ------------------------------------------------------------------------

    def build(self) -> None:
        """Build the services and the panels of this tab, and load the configured scene."""
        gui = self.client.gui
        with self.client.atomic():
            self.status = gui.add_markdown(self._status_text())
            self.guide = gui.add_markdown(self._guide_text())
            # Featurizing runs from several tabs (Features, Query, Teach): its bar sits above them.
            progress = gui.add_progress_bar(0.0, visible=False, animated=True)
            self.memory_view = MemoryView(
                self.client, self.add_cloud, self.app.config.max_display_points
            )
            self.memory_view.set_active_tab(self.active_tab)
            self.features = SceneFeatures(
                self.app.models,
                busy=self.busy,
                record_time=self.record_time,
                progress=progress,
            )
            self.scene_view = SceneView(
                self.client,
                self.add_cloud,
                self.features,
                lambda: self.memory_view.entry,
                self.app.config.max_display_points,
            )
            self.clicks = SceneClicks(self.client, self.callback, self._fan_click_mode)
            tabs = gui.add_tab_group()
            panels = []
            for tab in TABS:
                with tabs.add_tab(tab.title):
                    self._building = tab.title  # the callbacks it wraps now belong to it
                    try:
                        for cls in tab.panels:
                            if cls.title == tab.title:
                                panels.append(cls(self))
                            else:
                                with gui.add_folder(cls.title):
                                    panels.append(cls(self))
                    finally:
                        self._building = None
            self.panels = tuple(panels)
            self.tabs = tabs
            self._add_tab_commands()
        if self.app.config.scene is not None:
            with self.lock:
                try:
                    self.panel(ScenePanel).load_path(self.app.config.scene)
                except GrimError as exc:
                    self.notify_error(error_title(exc), error_body(exc))
        self.refresh_guide()
        self.ready = True

    def close(self) -> None:
        """Stop background work of this tab (called on disconnect and server stop; once)."""
        if self.closed:
            return
        self.closed = True
        log.info("client %s disconnected", self.client.client_id)
        for p in self.panels:
            p.close()

    # ---- a dropped connection: park, and take back -----------------------------------------

    def snapshot(self) -> ParkedSession:
        """This tab's records and each panel's view state, to park when the connection drops."""
        with self.lock:
            views: dict[str, dict[str, Any]] = {}
            for p in self.panels:
                try:
                    views[type(p).__name__] = p.view_state()
                except Exception:  # a panel's view state is a convenience, never a failure
                    log.exception("could not keep the view state of %s", type(p).__name__)
            return ParkedSession(self._scene, self._query, self.active_tab, views, time.monotonic())

    def restore(self, parked: ParkedSession) -> None:
        """Take back what a dropped connection of this browser left (records first, then each
        panel's view state), and say so in the tab."""
        self.callback(self._restore)(parked)

    def _restore(self, parked: ParkedSession) -> None:
        if parked.scene is not None:
            self.set_scene(parked.scene)
        if parked.query is not None:
            self.set_query(parked.query)
        for p in self.panels:
            p.restore_view(parked.panels.get(type(p).__name__, {}))
        self.restored = parked
        if parked.active_tab in TAB_TITLES:
            self.use_tab(parked.active_tab)
            self.show_tab(parked.active_tab)
        self.notify(
            "Session restored",
            f"The connection dropped and came back: {parked.describe()} restored.",
            color="green",
            seconds=12,
        )

    def _add_tab_commands(self) -> None:
        """One command per tab (the palette lists them; Alt+Shift+its letter opens it), and the
        page's watcher that presses a tab's hotkey whenever the page opens that tab: so the
        server always knows the tab shown, clicked or not, and scopes its drawings to it."""
        for tab in TABS:
            command = self.client.gui.add_command(
                f"Open the {tab.title} tab",
                hotkey=tab.key,  # type: ignore[arg-type]
                modifier=TAB_HOTKEY_MODIFIER,
            )
            command.on_trigger(self.callback(lambda _, t=tab.title: self._open_tab(t)))
        keys = json.dumps({t.title: t.key for t in TABS})
        self._run_js(_WATCH_TABS_JS.replace("KEYS", keys))

    def _open_tab(self, title: str) -> None:
        """A tab's command ran (its hotkey, the palette, or the page's watcher)."""
        self.use_tab(title)
        self.show_tab(title)

    def _run_js(self, source: str) -> None:
        self.client._websock_connection.queue_message(RunJavascriptMessage(source=source))

    def show_tab(self, title: str) -> None:
        """Open tab ``title`` in the browser. viser has no call for it, so the studio sends the
        page a few lines of its own JavaScript (viser's ``RunJavascriptMessage``, which viser
        itself uses to load plotly) that activate the tab's label once it is drawn, as the Enter
        key does."""
        if title not in TAB_TITLES:
            raise InputError(f"no tab {title!r} (tabs: {', '.join(TAB_TITLES)})")
        self._run_js(_SHOW_TAB_JS.replace("TITLE", json.dumps(title)))

    # ---- callbacks, notifications ----------------------------------------------------------

    def callback(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """Decorator for every GUI callback of this tab (see :func:`guard`).

        A callback wrapped while a panel is being built is that panel's control: when the user
        works it in the browser (the event names a client; a value the server sets does not),
        the panel's tab becomes the one in use (:meth:`use_tab`). Every callback refreshes the
        next-step line after it ran.
        """
        owner = self._building

        @functools.wraps(fn)
        def used(*args: Any, **kwargs: Any) -> Any:
            if owner is not None and args and getattr(args[0], "client_id", None) is not None:
                self.use_tab(owner)
            try:
                return fn(*args, **kwargs)
            finally:
                self.refresh_guide()

        return guard(used, lock=self.lock, notify=self.notify_error)

    def use_tab(self, title: str) -> None:
        """Make ``title`` the tab in use: every panel shows or hides its drawings for it."""
        if title == self.active_tab:
            return
        self.active_tab = title
        with self.client.atomic():
            self.memory_view.set_active_tab(title)
            for p in self.panels:
                p.on_tab_changed(title)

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

    def pick_tolerance(self, pixels: float = 6.0) -> float:
        """Angle of a few pixels in this tab's camera (the click-ray tolerance)."""
        cam = self.client.camera
        return pixel_tolerance_rad(cam.fov, cam.image_height, pixels)

    # ---- drawing, timings ------------------------------------------------------------------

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

    # ---- events: a record changes, every panel hears of it ---------------------------------

    def _status_text(self) -> str:
        parts = []
        if self._scene is None:
            parts.append("**Scene:** none (load one in *Scene*)")
        else:
            n_obj = len(self._scene.object_index)
            parts.append(
                f"**Scene:** {self._scene.name} · {len(self._scene.cloud):,} pts · object {n_obj:,} pts"
            )
        if self.read_only:
            parts.append("read-only")
        return " · ".join(parts)

    def _guide_text(self) -> str:
        """The next-step line: scene -> query -> grasps -> teach -> saved."""
        if self._scene is None:
            return "**Next:** load a scene in the Scene tab (pick an example, press Load example)."
        if self._query is None or self._query.prediction is None:
            return "**Next:** type a task in the Query tab and press Run query."
        demo = self.panel(DemoPanel) if self.panels else None
        if self.read_only or demo is None:
            return "**Next:** look at the grasps in the Grasps tab (red: GRIM's answer)."
        if demo.saved and demo.pose is not None and not demo.changed_since_save():
            return (
                f"**Done:** saved {demo.saved[-1].id}. Next: run the query again, or load "
                "another scene."
            )
        if demo.pose is not None:
            return "**Next:** drag the gizmo to adjust the gripper, then press Save as new entry."
        if self.active_tab in ("Grasps", "Teach"):
            return (
                "**Next:** if no grasp suits the task, teach one in the Teach tab (Click on the "
                "object to place a gripper)."
            )
        return (
            "**Next:** look at the grasps in the Grasps tab (red: GRIM's answer, magenta: the "
            "grasp transferred from memory)."
        )

    def refresh_guide(self) -> None:
        """Re-say the next step (sent only when it changed; nothing once the tab is gone)."""
        if self.closed:
            return
        text = self._guide_text()
        if self.guide.content != text:
            self.guide.content = text

    def set_scene(self, scene: SceneState | None) -> None:
        """The scene or the target object changed: draw it, drop everything computed from the
        old one (features, query), and tell every panel."""
        self._scene = scene
        self.features.reset(scene)
        self.scene_view.show(scene)
        self.status.content = self._status_text()
        for p in self.panels:
            p.on_scene_changed(scene)
        self.set_query(None)

    def set_query(self, query: QueryResult | None) -> None:
        """A new query result (or none): tell every panel."""
        self._query = query
        for p in self.panels:
            p.on_query_changed(query)
        self.refresh_guide()

    def transfer_from(self, entry_id: str | None) -> QueryResult:
        """Run GRIM for the current query from entry ``entry_id`` (``None``: the top hit)."""
        if self._query is None:
            raise InputError("run a query first")
        what = "the top hit" if entry_id is None else entry_id
        with self.busy("Aligning and transferring", f"from {what}"):
            result = run_grim(
                self._query,
                entry_id,
                memory=self.app.memory,
                models=self.app.models,
                viewpoint=scene_viewpoint(self._scene),
            )
        self.set_query(result)
        return result

    def memory_changed(self) -> None:
        """The memory store changed (this tab, another tab or another process)."""
        if self.closed or not self.ready:
            return
        self.callback(self._memory_changed)()

    def _memory_changed(self) -> None:
        for p in self.panels:
            p.on_memory_changed()

    def memory_search(self, query: CatalogQuery) -> None:
        """The Memory tab searched for ``query``: tell every panel (a bundle exports it)."""
        for p in self.panels:
            p.on_memory_search(query)

    def _fan_click_mode(self, armed: bool) -> None:
        for p in self.panels:
            p.on_click_mode(armed)
