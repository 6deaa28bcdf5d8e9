"""The studio application: one viser server, one guarded memory store, one session per browser.

:func:`create_app` builds and starts everything and returns a :class:`StudioApp`; tests call it
directly (``port=0`` picks a free port), the ``grim-studio serve`` command calls it and waits.

Threads: viser runs ``def`` callbacks on a thread pool, so

* the memory store is shared by every browser tab behind one lock (:class:`SharedMemory`); a
  write wakes a watcher thread that refreshes every tab's memory list, and the same thread polls
  ``MemoryStore.generation()`` so entries written by another process (the CLI) appear too;
* the models (image backbone, text encoder) are loaded once, lazily, and used under a lock
  (:class:`Models`);
* all state of one browser tab lives in its :class:`~grim_studio.panels.session.ClientSession`,
  whose callbacks run one at a time under the session's own lock; when its connection drops,
  its state is parked under a key kept in the browser's storage and handed back to the session
  that browser opens next (:meth:`StudioApp.park`).
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import viser

from grim import InputError, MemoryStore, MemoryStoreError
from grim.memory import DEFAULT_ENTRY_POINTS
from grim_studio._guard import AccessGuard, is_loopback, start_viser
from grim_studio._resources import example_scenes
from grim_studio.state import ParkedSession

if TYPE_CHECKING:
    from grim_studio.panels.session import ClientSession

log = logging.getLogger(__name__)

T = TypeVar("T")

RESUME_STORAGE_KEY = "grim-studio-resume"
"""The browser localStorage key of the tab's resume key (viser namespaces it per origin)."""
PARKED_MAX = 8
"""At most this many dropped tabs' states are kept (the oldest goes first)."""
PARKED_TTL_S = 30 * 60.0
"""A dropped tab's state is kept this long for its browser to come back."""
_RESUME_KEY_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_")

DEFAULT_EXAMPLES_DIR = example_scenes()
"""A checkout's ``examples/scenes``, else the scenes a wheel carries (:mod:`._resources`)."""


@dataclass(frozen=True)
class StudioConfig:
    """Settings of one studio server.

    Attributes:
        memory_dir: the memory store folder.
        scene: a cloud (or RGB-D folder) to load in every new tab, or ``None``.
        task: the task text pre-filled in the query panel.
        read_only: hide every control that writes to the memory.
        examples_dir: folder of example scenes offered in the scene panel (may be empty).
        backbone: image backbone id used to featurize scene objects.
        text_model: text encoder id used to embed task texts.
        device: torch device both models run on (``"cpu"``, ``"cuda:0"``).
        max_display_points: clouds above this are drawn from a subset (display only).
        entry_points: the point budget of an entry saved in the Teach tab (its cloud is
            thinned as the shipped entries are, :func:`grim.memory.thin_to_entry_budget`).
        poll_interval_s: how often the memory store is checked for writes by other processes.
        allowed_paths: extra folders (or files) whose paths the browser may name (``--allow-path``);
            the examples, the memory folder and ``scene`` are always allowed.
    """

    memory_dir: Path
    scene: Path | None = None
    task: str = ""
    read_only: bool = False
    examples_dir: Path = DEFAULT_EXAMPLES_DIR
    backbone: str | None = None
    text_model: str | None = None
    device: str = "cpu"
    max_display_points: int = 100_000
    entry_points: int = DEFAULT_ENTRY_POINTS
    poll_interval_s: float = 1.0
    allowed_paths: tuple[Path, ...] = ()

    def path_roots(self) -> tuple[Path, ...]:
        """Every folder or file the browser may name: examples, memory, scene, allowed paths."""
        scene = () if self.scene is None else (self.scene,)
        return (self.examples_dir, self.memory_dir, *scene, *self.allowed_paths)


class SharedMemory:
    """The one :class:`~grim.memory.MemoryStore` of a server, shared by all tabs.

    Every access goes through :meth:`read` or :meth:`write`, which hold one re-entrant lock, so
    two tabs saving at once are serialised (the store's own file lock also guards against other
    processes). A write wakes the server's watcher, which refreshes every tab.
    """

    def __init__(self, root: Path, *, read_only: bool) -> None:
        self.root = Path(root)
        self.read_only = read_only
        if read_only and not self.root.is_dir():
            raise MemoryStoreError(f"memory folder {self.root} does not exist (read-only mode)")
        self._lock = threading.RLock()
        self._store = MemoryStore(self.root, create=not read_only)
        self.changed = threading.Event()

    def read(self, fn: Callable[[MemoryStore], T]) -> T:
        """Run ``fn(store)`` under the lock and return its result."""
        with self._lock:
            return fn(self._store)

    def write(self, fn: Callable[[MemoryStore], T]) -> T:
        """Run a writing ``fn(store)`` under the lock; refused in read-only mode."""
        if self.read_only:
            raise InputError("the studio runs with --read-only: the memory cannot be changed")
        with self._lock:
            try:
                return fn(self._store)
            finally:
                self.changed.set()

    def generation(self) -> Any:
        """The store's generation marker (changes on every write, by any process)."""
        with self._lock:
            return self._store.generation()


class Models:
    """The image backbone and the text encoder, loaded once on first use (on ``device``) and
    shared by every tab; inference runs under :attr:`lock` (two shared cores, and models are
    not re-entrant)."""

    def __init__(
        self, backbone: str | None, text_model: str | None, *, device: str = "cpu"
    ) -> None:
        self.backbone_name = backbone
        self.text_model_name = text_model
        self.device = device
        self.lock = threading.RLock()
        self._loaded: dict[str, Any] = {}

    def _load_once(self, kind: str, load: Callable[..., Any], name: str | None) -> Any:
        """``load(name)`` (the default without a name) on :attr:`device` the first time, the
        same model after."""
        with self.lock:
            if kind not in self._loaded:
                args = () if name is None else (name,)
                self._loaded[kind] = load(*args, device=self.device)
            return self._loaded[kind]

    def backbone(self) -> Any:
        from grim.features import get_backbone

        return self._load_once("backbone", get_backbone, self.backbone_name)

    def preload(self) -> None:
        """Load both models now (errors are logged; the first use reports them again)."""
        try:
            self.text_encoder()
            self.backbone()
        except Exception:
            log.exception("could not preload the models")

    def text_encoder(self) -> Any:
        from grim.features import get_text_encoder

        return self._load_once("text", get_text_encoder, self.text_model_name)


@dataclass
class _Timings:
    """Server-side timings (seconds) gathered by sessions, for the README and benchmarks."""

    samples: dict[str, list[float]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, name: str, seconds: float) -> None:
        with self.lock:
            self.samples.setdefault(name, []).append(seconds)

    def get(self, name: str) -> list[float]:
        with self.lock:
            return list(self.samples.get(name, []))


class StudioApp:
    """A running studio: the viser server, the shared memory, the models and the sessions.

    Build it with :func:`create_app`; :meth:`stop` shuts the server down.
    """

    def __init__(
        self,
        config: StudioConfig,
        server: viser.ViserServer,
        memory: SharedMemory,
        models: Models | None = None,
        guard: AccessGuard | None = None,
    ) -> None:
        from grim_studio.panels.session import ClientSession

        self.config = config
        self._guard = guard
        self.server = server
        self.memory = memory
        self.models = (
            Models(config.backbone, config.text_model, device=config.device)
            if models is None
            else models
        )
        self.timings = _Timings()
        self._session_cls = ClientSession
        self._sessions: dict[int, ClientSession] = {}
        self._sessions_lock = threading.Lock()
        self._session_added = threading.Condition(self._sessions_lock)
        self._stopping = threading.Event()
        self._refresh_pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="grim-refresh")
        self._parked: dict[str, ParkedSession] = {}
        self._parked_changed = threading.Condition(self._sessions_lock)
        """Notified when a dropped tab is parked or leaves the session table."""
        self._last_generation = memory.generation()
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)
        self._watcher = threading.Thread(
            target=self._watch_memory, name="grim-memory-watch", daemon=True
        )
        self._watcher.start()

    # ---- addresses -----------------------------------------------------------------------

    @property
    def host(self) -> str:
        return self.server.get_host()

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def token(self) -> str | None:
        """The secret every request must carry, or ``None`` (loopback-only studio)."""
        return self._guard.token if self._guard is not None else None

    @property
    def url(self) -> str:
        """The address to open; it carries ``?token=`` when one is required."""
        base = f"http://{self.host}:{self.port}"
        return base if self.token is None else f"{base}/?token={self.token}"

    # ---- sessions ------------------------------------------------------------------------

    def sessions(self) -> dict[int, Any]:
        """A copy of ``client_id -> ClientSession`` for the connected tabs."""
        with self._sessions_lock:
            return dict(self._sessions)

    def wait_for_session(self, timeout: float = 30.0, *, exclude: tuple[int, ...] = ()) -> Any:
        """The newest connected session not in ``exclude``, waiting up to ``timeout`` s for one
        to connect and finish building its panels."""
        deadline = time.monotonic() + timeout
        with self._session_added:
            while True:
                ready = [s for cid, s in self._sessions.items() if cid not in exclude and s.ready]
                if ready:
                    return max(ready, key=lambda s: s.client.client_id)
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no browser session connected within {timeout} s")
                self._session_added.wait(min(left, 0.2))

    def _on_connect(self, client: viser.ClientHandle) -> None:
        t0 = time.perf_counter()
        try:
            session = self._session_cls(self, client)
            session.build()
        except Exception:
            log.exception("could not build the studio for client %s", client.client_id)
            client.add_notification(
                "The studio could not start for this tab",
                "See the server log; reload the page to retry.",
                color="red",
            )
            return
        with self._session_added:
            self._sessions[client.client_id] = session
            self._session_added.notify_all()
        self.timings.add("session_build", time.perf_counter() - t0)
        log.info(
            "client %s connected (%.0f ms to build)",
            client.client_id,
            1e3 * (time.perf_counter() - t0),
        )
        self._resume(session)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._sessions_lock:
            session = self._sessions.get(client.client_id)
        if session is None:
            return
        try:  # parked before the session leaves the table: a reconnect waits for it (_resume)
            if session.resume_key is not None and not self._stopping.is_set():
                self.park(session.resume_key, session.snapshot())
                log.info("client %s: kept its state for a reconnect", client.client_id)
        finally:
            with self._parked_changed:
                self._sessions.pop(client.client_id, None)
                self._parked_changed.notify_all()
            session.close()

    # ---- reconnects ----------------------------------------------------------------------

    def _resume(self, session: ClientSession) -> None:
        """Give a new tab a resume key in its browser's storage (a fresh one, or the one it
        has), and the state a dropped connection with that key left, if any.

        A viser reconnect is a new client: without this, a dropped WebSocket resets the tab.
        The key is random (unguessable), lives in the studio origin's localStorage (another
        origin cannot read it) and is never logged."""
        client = session.client
        try:
            key = client.local_storage.get_item(RESUME_STORAGE_KEY, timeout=15.0)
        except (RuntimeError, TimeoutError) as exc:
            log.warning("client %s: no browser storage (%s): no resume", client.client_id, exc)
            return
        if not key or not (16 <= len(key) <= 64 and set(key) <= _RESUME_KEY_CHARS):
            key = secrets.token_urlsafe(24)
            client.local_storage.set_item(RESUME_STORAGE_KEY, key)
        session.resume_key = key
        parked = self.take_parked(key)
        if parked is None:
            parked = self._wait_for_dropped(key, session)
        if parked is not None and not session.closed:
            session.restore(parked)
            log.info("client %s reconnected: restored %s", client.client_id, parked.describe())

    def _wait_for_dropped(self, key: str, session: ClientSession) -> ParkedSession | None:
        """A reconnect can arrive before the dropped connection's disconnect was handled: when
        a session with this key has lost its client but is not parked yet, wait for it."""
        deadline = time.monotonic() + 20.0
        with self._parked_changed:
            while True:
                if key in self._parked:
                    return self._parked.pop(key)
                live = self.server.get_clients()
                dying = [
                    s
                    for s in self._sessions.values()
                    if s is not session and s.resume_key == key and s.client.client_id not in live
                ]
                left = deadline - time.monotonic()
                if not dying or left <= 0:
                    return None
                self._parked_changed.wait(min(left, 0.5))

    def park(self, key: str, parked: ParkedSession) -> None:
        """Keep a dropped tab's state under its browser's resume key (bounded, expiring)."""
        with self._parked_changed:
            self._expire_parked()
            self._parked.pop(key, None)
            self._parked[key] = parked
            while len(self._parked) > PARKED_MAX:
                self._parked.pop(next(iter(self._parked)))
            self._parked_changed.notify_all()

    def take_parked(self, key: str) -> ParkedSession | None:
        """The state parked under ``key`` (removed: it comes back once), or ``None``."""
        with self._parked_changed:
            self._expire_parked()
            return self._parked.pop(key, None)

    def _expire_parked(self) -> None:
        now = time.monotonic()
        for k in [k for k, p in self._parked.items() if now - p.parked_at > PARKED_TTL_S]:
            del self._parked[k]

    # ---- memory watcher ------------------------------------------------------------------

    def _watch_memory(self) -> None:
        """Refresh every tab after a write (this server's or another process's)."""
        while not self._stopping.is_set():
            woke = self.memory.changed.wait(self.config.poll_interval_s)
            if self._stopping.is_set():
                return
            if woke:
                self.memory.changed.clear()
            try:
                gen = self.memory.generation()
            except Exception:
                log.exception("could not read the memory store's generation")
                continue
            if gen == self._last_generation:
                continue
            self._last_generation = gen
            for session in self.sessions().values():
                self._refresh_pool.submit(session.memory_changed)

    # ---- lifecycle -----------------------------------------------------------------------

    def stop(self) -> None:
        """Stop the server and the watcher (idempotent)."""
        if self._stopping.is_set():
            return
        self._stopping.set()
        self.memory.changed.set()
        for session in self.sessions().values():
            session.close()
        self.server.stop()
        self._refresh_pool.shutdown(wait=False, cancel_futures=True)
        self._watcher.join(timeout=5)

    def wait(self) -> None:
        """Block until interrupted (Ctrl-C), then stop."""
        try:
            while not self._stopping.is_set():
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()

    def __enter__(self) -> StudioApp:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def create_app(
    memory_dir: str | Path,
    *,
    scene: str | Path | None = None,
    task: str = "",
    host: str = "127.0.0.1",
    port: int = 8080,
    token: str | None = None,
    read_only: bool = False,
    examples_dir: str | Path | None = None,
    backbone: str | None = None,
    text_model: str | None = None,
    device: str = "cpu",
    max_display_points: int = 100_000,
    entry_points: int = DEFAULT_ENTRY_POINTS,
    poll_interval_s: float = 1.0,
    allow_paths: Sequence[str | Path] = (),
    models: Models | None = None,
    preload_models: bool = False,
    verbose: bool = False,
) -> StudioApp:
    """Start a studio server and return it (running; call :meth:`StudioApp.stop`).

    Args:
        memory_dir: the memory store folder (created unless ``read_only``).
        scene: a scene cloud (``.ply/.pcd/.npz/.npy``) or RGB-D folder loaded in every new tab.
        task: task text pre-filled in the query panel.
        host: interface to bind; ``127.0.0.1`` keeps the studio local to this machine.
        port: TCP port; ``0`` picks a free one (see :attr:`StudioApp.port`).
        token: a secret every request must carry (``?token=`` or the cookie the page sets);
            generated with :func:`secrets.token_urlsafe` when ``host`` is not loopback.
        read_only: hide every control that writes to the memory.
        examples_dir: example scenes folder (default ``examples/scenes`` of the checkout).
        backbone: image backbone id (default: GRIM's offline default).
        text_model: text encoder id (default: GRIM's offline default).
        device: torch device of both models (checked here, before the server starts).
        max_display_points: display-only downsampling threshold.
        entry_points: point budget of an entry saved in the Teach tab (default: that of the
            shipped entries).
        poll_interval_s: how often to look for writes by other processes.
        allow_paths: more folders whose files the browser may load by path (the examples, the
            memory folder and ``scene`` always may; nothing else).
        models: share already loaded models (tests); by default the app loads its own.
        preload_models: load the backbone and text encoder in a background thread now, so
            the first query does not wait for them.
        verbose: let viser print its banner.

    Raises:
        InputError: a bad argument (port, missing scene file, not a torch device).
        ModelUnavailableError: ``device`` is not on this machine (CUDA without a GPU).
        MemoryStoreError: the memory folder cannot be opened.
    """
    if not isinstance(port, int) or not 0 <= port <= 65535:
        raise InputError(f"port: must be an integer in 0..65535, got {port!r}")
    scene_path = None if scene is None else Path(scene)
    if scene_path is not None and not scene_path.exists():
        raise InputError(f"scene: {scene_path} does not exist")
    if isinstance(entry_points, bool) or not isinstance(entry_points, int) or entry_points < 10:
        raise InputError(f"entry_points: must be an integer >= 10, got {entry_points!r}")
    for extra in allow_paths:
        if not Path(extra).exists():
            raise InputError(f"allow_paths: {extra} does not exist")
    from grim.features import check_device

    device = check_device(device, "device")
    config = StudioConfig(
        memory_dir=Path(memory_dir),
        scene=scene_path,
        task=task,
        read_only=read_only,
        examples_dir=DEFAULT_EXAMPLES_DIR if examples_dir is None else Path(examples_dir),
        backbone=backbone,
        text_model=text_model,
        device=device,
        max_display_points=int(max_display_points),
        entry_points=entry_points,
        poll_interval_s=float(poll_interval_s),
        allowed_paths=tuple(Path(p) for p in allow_paths),
    )
    if token is not None and not token:
        raise InputError("token: must not be empty")
    if token is None and not is_loopback(host):
        token = secrets.token_urlsafe(24)
    memory = SharedMemory(config.memory_dir, read_only=read_only)
    guard = AccessGuard(host, token)
    server = start_viser(guard, host=host, port=port, label="GRIM Studio", verbose=verbose)
    try:
        server.gui.configure_theme(
            show_share_button=False, control_width="large", brand_color=(34, 110, 180)
        )
        app = StudioApp(config, server, memory, models, guard)
    except Exception:
        server.stop()
        raise
    if preload_models:
        threading.Thread(target=app.models.preload, name="grim-preload", daemon=True).start()
    return app
