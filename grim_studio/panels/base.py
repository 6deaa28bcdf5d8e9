"""What every panel builds on: the :class:`Panel` base with its event hooks, the narrow
:class:`Services` interface a panel gets instead of the session, and the shared GUI helpers.

This module is a leaf: it imports no panel and not the session. A panel reads the tab's records
(:mod:`grim_studio.state`) and asks the session for the few things that span panels -- replace
the scene or the query, featurize, draw the two clouds, listen to scene clicks -- through
:class:`Services`; the session tells every panel what changed through the hooks. Panels never
call each other.
"""

from __future__ import annotations

import functools
import logging
import threading
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, TypeVar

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
from grim.memory.catalog import CatalogQuery
from grim.types import SOURCES
from grim_studio.state import QueryResult, SceneState

if TYPE_CHECKING:
    from grim_studio.app import Models, SharedMemory, StudioConfig
    from grim_studio.panels.memory_view import MemoryView
    from grim_studio.panels.services import SceneClicks, SceneFeatures, SceneView

log = logging.getLogger(__name__)

F = TypeVar("F", bound=Callable[..., Any])

ALL = "(all)"
"""The filter choice that lets every value through."""

# Which tabs show which 3D drawings (the scene cloud shows everywhere); docs/studio.md says so.
QUERY_CLOUD_TABS = frozenset({"Query", "Align", "Grasps"})
"""Tabs that show the query's memory cloud, aligned on the scene object."""
BESIDE_CLOUD_TABS = frozenset({"Memory"})
"""Tabs that show the entry the Memory tab put beside the scene."""
GRASP_TABS = frozenset({"Query", "Grasps"})
"""Tabs that show the candidate grippers, G_S and the chosen grasp."""
TEACH_TABS = frozenset({"Teach"})
"""Tabs that show the Teach gripper, its gizmo and the clicked point."""
SCENE_TABS = frozenset({"Scene"})
"""Tabs that show the Scene tab's crop box."""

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


def entry_label(summary: Any) -> str:
    """The dropdown label of a memory entry summary: ``id · object · task``."""
    return f"{summary.id} · {summary.object_name} · {summary.task}"


def human_bytes(n: int) -> str:
    """A size in the one unit every notice uses: ``"3.2 MB"`` (decimal; bytes below 1 kB)."""
    if n < 1000:
        return f"{n} bytes"
    unit, scale = next(
        (u, f) for u, f in (("kB", 1e3), ("MB", 1e6), ("GB", 1e9)) if n < f * 1000 or u == "GB"
    )
    return f"{n / scale:.1f} {unit}"


def over_limit(size: int, limit: int) -> str:
    """The text of a size refusal, in the units of :func:`human_bytes`."""
    return f"{human_bytes(size)} is over the {human_bytes(limit)} limit"


class SearchFields:
    """The fields that search the memory's catalog -- free text, object, task, source -- of the
    Memory tab, whose bundles export what they find (a search reads the index's name columns,
    no entry)."""

    def __init__(self, gui: viser.GuiApi) -> None:
        self.text = gui.add_text(
            "Search", "", hint="Words that must all appear in the id, object name or task"
        )
        self.object = gui.add_text("Object contains", "")
        self.task = gui.add_text("Task contains", "")
        self.source = gui.add_dropdown("Source", (ALL, *SOURCES))
        self._handles = (self.text, self.object, self.task, self.source)

    def on_update(self, fn: Callable[[Any], None]) -> None:
        """Call ``fn(event)`` when any field changes."""
        for h in self._handles:
            h.on_update(fn)

    def query(self) -> CatalogQuery:
        """The search the fields hold."""
        src = str(self.source.value)
        return CatalogQuery(
            text=str(self.text.value),
            object_contains=str(self.object.value),
            task_contains=str(self.task.value),
            source=None if src == ALL else src,
        )


class Services(Protocol):
    """What a panel may ask of its tab's session (implemented by
    :class:`~grim_studio.panels.session.ClientSession`).

    Attributes:
        client: the viser client handle of the tab (its GUI, scene and camera).
        memory_view: the memory cloud node (one entry drawn at a pose).
        scene_view: the scene cloud node.
        features: the target object's features and the clouds' colour mode.
        clicks: who listens to clicks in the 3D view.
        active_tab: the title of the tab in use (the one whose control was touched last).
    """

    client: viser.ClientHandle
    active_tab: str
    memory_view: MemoryView
    scene_view: SceneView
    features: SceneFeatures
    clicks: SceneClicks

    @property
    def config(self) -> StudioConfig: ...

    @property
    def memory(self) -> SharedMemory: ...

    @property
    def models(self) -> Models: ...

    @property
    def read_only(self) -> bool: ...

    @property
    def scene(self) -> SceneState | None: ...

    @property
    def query(self) -> QueryResult | None: ...

    def set_scene(self, scene: SceneState | None) -> None:
        """Make ``scene`` the tab's scene (drops the query); every panel hears of it."""

    def set_query(self, query: QueryResult | None) -> None:
        """Make ``query`` the tab's query; every panel hears of it."""

    def transfer_from(self, entry_id: str | None) -> QueryResult:
        """Run GRIM for the current query from entry ``entry_id`` (``None``: the top hit) and
        make the result the tab's query."""

    def memory_changed(self) -> None:
        """The memory store was written: every panel re-reads what it shows of it."""

    def memory_search(self, query: CatalogQuery) -> None:
        """The Memory tab searched for ``query``: every panel hears of it."""

    def callback(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """Wrap a GUI callback (one at a time per tab; exceptions become notifications)."""

    def notify(
        self, title: str, body: str, *, color: Any = "blue", seconds: float | None = 6.0
    ) -> None:
        """Show a notification in this tab."""

    def busy(self, title: str, body: str = "") -> AbstractContextManager[None]:
        """A loading notification shown while a long step runs."""

    def record_time(self, name: str, seconds: float) -> None:
        """Add a server-side timing sample (benchmarks and tests read them)."""

    def pick_tolerance(self, pixels: float = 6.0) -> float:
        """The click-ray tolerance: the angle of a few pixels in this tab's camera."""


class Panel:
    """The controls of one tab, or of one folder in a tab (the session's ``TABS`` says which). A
    subclass sets :attr:`title`, builds its controls in ``__init__`` and overrides the hooks it
    cares about; every hook defaults to nothing.

    The session calls the hooks under the tab's lock, in the order of ``TABS``.
    """

    title: ClassVar[str] = ""
    """The label of its tab, or of its folder when it shares a tab."""

    def __init__(self, services: Services) -> None:
        self.services = services

    def on_scene_changed(self, scene: SceneState | None) -> None:
        """The scene or the target object changed (the query is dropped right after)."""

    def on_query_changed(self, query: QueryResult | None) -> None:
        """A query ran, GRIM ran from another entry, or the query was dropped."""

    def on_memory_changed(self) -> None:
        """The memory store changed (this tab, another tab or another process)."""

    def on_click_mode(self, armed: bool) -> None:
        """A panel started (``True``) or stopped listening to clicks in the 3D view."""

    def on_tab_changed(self, tab: str) -> None:
        """Another tab is in use (its label): show or hide this panel's 3D drawings."""

    def on_memory_search(self, query: CatalogQuery) -> None:
        """The Memory tab's search is now ``query`` (what a bundle exports)."""

    def view_state(self) -> dict[str, Any]:
        """What the user set in this panel that a reconnected tab should get back (field
        values, the page, the selection; records are the session's), as plain values."""
        return {}

    def restore_view(self, state: dict[str, Any]) -> None:
        """Take back :meth:`view_state` after a reconnect (the records are restored first);
        values that no longer apply (an entry since deleted) are skipped."""

    def close(self) -> None:
        """The tab is going away: stop background work."""
