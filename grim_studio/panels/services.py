"""The small services a tab's session owns for what spans panels.

* :class:`SceneFeatures` -- the target object's features (computed once per object, by whichever
  panel needs them first) and the colour mode of the clouds (RGB or the features' joint PCA);
* :class:`SceneView` -- the scene cloud node at ``/scene/cloud`` and its colours;
* :class:`SceneClicks` -- which panel hears clicks in the 3D view;
* :func:`run_grim` -- GRIM's pipeline for a query from a chosen memory entry;
* :class:`ServerPaths` -- which folders a path typed in the browser may name;
* :func:`scene_viewpoint` -- the camera centre of the scene's RGB-D view (the sampler's and the
  segmentation's viewpoint).

None of them knows a panel; the session builds them and hands them to the panels through
:class:`~grim_studio.panels.base.Services`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import viser

from grim.errors import InputError
from grim.types import FeatureCloud, MemoryEntry
from grim_studio.draw import (
    cloud_colors,
    display_indices,
    object_feature_colors,
    point_size_for,
    scene_display_colors,
)
from grim_studio.panels.base import setv
from grim_studio.state import QueryResult, SceneState

if TYPE_CHECKING:
    from grim_studio.app import Models, SharedMemory

MAX_OBJECT_POINTS = 100_000
"""A target object larger than this is almost surely the whole scene: pick the object first."""

RGB = "RGB"
PCA = "PCA features"
SCENE_NODE = "/scene/cloud"

AddCloud = Callable[..., viser.PointCloudHandle]

OUTSIDE_ROOTS = "not inside an allowed folder (the server's --allow-path option adds folders)"
"""The one answer for a path outside the roots: the same whether it exists or not, so the
browser learns nothing about the server's files."""


def refuse_uploads_over(
    client: viser.ClientHandle,
    button: viser.GuiUploadButtonHandle,
    max_bytes: int,
    on_refuse: Callable[[str, int], None],
) -> bool:
    """Drop an upload to ``button`` as soon as the browser declares more than ``max_bytes``.

    viser buffers every part of an upload in memory and offers no size limit; its
    ``FileTransferStartUpload`` message declares ``size_bytes`` first. This handler runs after
    viser's (same message, registered later), removes the transfer so the parts that follow are
    ignored, and calls ``on_refuse(filename, size_bytes)``. It uses viser's private
    ``_websock_connection`` and ``GuiApi._current_file_upload_states`` (viser 1.1, checked with
    :mod:`grim_studio._guard`); returns ``False`` (the panel's after-upload size check remains)
    when they are missing.
    """
    from viser import _messages

    conn = getattr(client, "_websock_connection", None)
    states = getattr(client.gui, "_current_file_upload_states", None)
    start = getattr(_messages, "FileTransferStartUpload", None)
    if conn is None or not isinstance(states, dict) or start is None:
        return False
    uuid = button._impl.uuid

    def on_start(_client_id: Any, message: Any) -> None:
        if message.source_component_uuid == uuid and message.size_bytes > max_bytes:
            states.pop(message.transfer_uuid, None)
            on_refuse(str(message.filename), int(message.size_bytes))

    conn.register_handler(start, on_start)
    return True


class ServerPaths:
    """The folders (and files) a path typed in the browser may name, symlinks resolved.

    The studio reads files on the server for whoever holds the page; confining them to the
    examples, the memory folder, the ``--scene`` and each ``--allow-path`` keeps it from reading
    anything else (``/etc/...``, ``~/.ssh``) or telling whether it exists.
    """

    def __init__(self, roots: tuple[Path, ...]) -> None:
        self.roots = tuple(Path(r).resolve() for r in roots)

    def check(self, text: str | Path, what: str = "path") -> Path:
        """The resolved path named by ``text``; :class:`InputError` when it is outside."""
        try:
            path = Path(text).expanduser().resolve()
        except (OSError, RuntimeError, ValueError) as exc:  # a symlink loop, a NUL byte
            raise InputError(f"{what}: {OUTSIDE_ROOTS}") from exc
        if not any(path == r or r in path.parents for r in self.roots):
            raise InputError(f"{what}: {OUTSIDE_ROOTS}")
        return path


class SceneFeatures:
    """The target object's per-point features and the colour mode of both clouds.

    The features are computed once per target object (:meth:`ensure`); the PCA colours are fitted
    jointly on the object's and a memory entry's features (:func:`grim.features.joint_pca`), so
    the same part of two objects gets the same colour.
    """

    def __init__(
        self,
        models: Models,
        *,
        busy: Callable[[str, str], AbstractContextManager[None]],
        record_time: Callable[[str, float], None],
        progress: Any,  # viser does not export its progress bar handle type
    ) -> None:
        self.models = models
        self._busy = busy
        self._record_time = record_time
        self.progress = progress
        self.scene: SceneState | None = None
        self.featurized: FeatureCloud | None = None
        """The current target object with features, or ``None`` until featurized."""
        self.seconds: float | None = None
        """How long featurizing :attr:`featurized` took."""
        self.mode = RGB
        self._pca_cache: tuple[tuple[int, str, int], np.ndarray, np.ndarray] | None = None

    def reset(self, scene: SceneState | None) -> None:
        """A new scene or target object: forget its features, back to RGB colours."""
        self.scene = scene
        self.featurized = None
        self.seconds = None
        self._pca_cache = None
        self.mode = RGB

    def ensure(self, *, force: bool = False) -> FeatureCloud:
        """The target object with per-point features (computed once per object)."""
        from grim.features import featurize_cloud

        scene = self.scene
        if scene is None:
            raise InputError("load a scene first (Scene tab)")
        if self.featurized is not None and not force:
            return self.featurized
        obj = scene.object_cloud
        if len(obj) > MAX_OBJECT_POINTS:
            raise InputError(
                f"the target object has {len(obj):,} points -- that is the whole scene. Pick the "
                "object first (Scene tab: Find objects then click it, or a crop box)"
            )
        models = self.models
        self.progress.visible = True
        setv(self.progress, 0.0)
        stop = threading.Event()
        t0 = time.perf_counter()
        # The backbone reports no progress, so the bar fills on a time estimate and stays striped.
        expected = 2.0 + len(obj) / 20_000.0

        def tick() -> None:
            while not stop.wait(0.3):
                done = 100.0 * (time.perf_counter() - t0) / expected
                setv(self.progress, float(min(95.0, done)))

        ticker = threading.Thread(target=tick, daemon=True)
        ticker.start()
        try:
            with self._busy("Featurizing the scene object", f"{len(obj):,} points"):
                backbone = models.backbone()
                with models.lock:
                    # Lift from the real RGB-D view(s) the scene came from, else from rendered ones.
                    feat = featurize_cloud(obj, backbone, views=list(scene.views) or None)
        finally:
            stop.set()
            ticker.join()
            setv(self.progress, 100.0)
            self.progress.visible = False
        self.seconds = time.perf_counter() - t0
        self._record_time("featurize_scene", self.seconds)
        self.featurized = feat
        self._pca_cache = None
        return feat

    # ---- colouring -------------------------------------------------------------------------

    def set_mode(self, mode: str) -> bool:
        """Colour by ``mode`` (:data:`RGB` or :data:`PCA`, which featurizes first); ``True``
        when the mode changed (the clouds need new colours)."""
        if mode not in (RGB, PCA):
            raise InputError(f"colour mode {mode!r}: expected {RGB!r} or {PCA!r}")
        if mode == PCA:
            self.ensure()
        changed = mode != self.mode
        self.mode = mode
        return changed

    def _joint(self, entry: MemoryEntry | None) -> tuple[np.ndarray, np.ndarray | None]:
        from grim.features import joint_pca, pca_colors

        feat = self.featurized
        assert feat is not None and feat.features is not None
        mem = None
        if (
            entry is not None
            and entry.cloud.features is not None
            and entry.cloud.feature_dim == feat.feature_dim
        ):
            mem = entry.cloud.features
        key = (
            id(feat),
            "" if mem is None or entry is None else f"{entry.id}@{entry.revision}",
            0,
        )
        if self._pca_cache is not None and self._pca_cache[0] == key:
            return self._pca_cache[1], self._pca_cache[2]
        a3, b3, _ = joint_pca(feat.features, mem, 3)
        ca, cb_ = pca_colors(a3, b3)
        self._pca_cache = (key, ca, cb_ if cb_ is not None else np.zeros((0, 3), np.uint8))
        return ca, cb_

    def scene_colors(self, entry: MemoryEntry | None) -> np.ndarray | None:
        """``(N, 3)`` colours of the whole scene cloud in PCA mode (object points PCA-coloured
        jointly with ``entry``, the rest in faded RGB), or ``None`` for RGB."""
        scene = self.scene
        if self.mode != PCA or scene is None or self.featurized is None:
            return None
        obj_colors, _ = self._joint(entry)
        return object_feature_colors(
            scene.cloud.colors, len(scene.cloud), scene.object_index, obj_colors
        )

    def memory_colors(self, entry: MemoryEntry) -> np.ndarray | None:
        """PCA colours of a memory entry (joint with the scene object), or ``None`` for RGB."""
        if (
            self.mode != PCA
            or self.scene is None
            or self.featurized is None
            or entry.cloud.features is None
        ):
            return None
        _, mem_colors = self._joint(entry)
        return mem_colors


class SceneView:
    """The scene cloud node: drawn from a fixed subset of at most ``max_points`` points (every
    computation uses all of them), coloured by RGB or features, the target object highlighted,
    or by cluster while a segmentation is shown."""

    def __init__(
        self,
        client: viser.ClientHandle,
        add_cloud: AddCloud,
        features: SceneFeatures,
        memory_entry: Callable[[], MemoryEntry | None],
        max_points: int,
    ) -> None:
        self.client = client
        self._add_cloud = add_cloud
        self._features = features
        self._memory_entry = memory_entry
        self.max_points = max_points
        self.scene: SceneState | None = None
        self.labels: np.ndarray | None = None
        """``(N,)`` cluster labels drawn instead of the object highlight, or ``None``."""
        self.handle: viser.PointCloudHandle | None = None
        self.display_idx: np.ndarray | None = None

    def show(self, scene: SceneState | None) -> None:
        """Draw ``scene``: a new cloud is sent (and the camera framed on its target object); the
        same cloud with another target object only gets new colours."""
        previous, self.scene, self.labels = self.scene, scene, None
        if scene is None:
            if self.handle is not None:
                self.handle.remove()
            self.handle = self.display_idx = None
            return
        if previous is not None and previous.cloud is scene.cloud and self.handle is not None:
            self.recolor()
            return
        self.display_idx = display_indices(len(scene.cloud), self.max_points)
        self.handle = self._add_cloud(
            SCENE_NODE,
            scene.cloud.points[self.display_idx],
            self.colors(),
            point_size=point_size_for(scene.cloud.points, len(self.display_idx)),
            point_shape="circle",
        )
        self._frame_camera(scene.object_cloud.points)

    def set_labels(self, labels: np.ndarray | None) -> None:
        """Colour by cluster (``labels``, ``-1`` = plane / noise), or back (``None``)."""
        self.labels = labels
        self.recolor()

    def colors(self) -> np.ndarray:
        """Colours of the displayed points."""
        scene = self.scene
        assert scene is not None and self.display_idx is not None
        base = self._features.scene_colors(self._memory_entry())
        if base is None:
            base = cloud_colors(scene.cloud.colors, len(scene.cloud))
        return scene_display_colors(base, scene.object_index, self.labels)[self.display_idx]

    def recolor(self) -> None:
        """Re-send only the colours of the scene cloud (its points stay)."""
        if self.handle is not None and self.scene is not None:
            self.handle.colors = self.colors()

    @property
    def n_shown(self) -> int:
        """How many points are drawn."""
        if self.display_idx is not None:
            return len(self.display_idx)
        return 0 if self.scene is None else len(self.scene.cloud)

    def _frame_camera(self, points: np.ndarray) -> None:
        cam = self.client.camera
        lo, hi = points.min(axis=0), points.max(axis=0)
        centre = (lo + hi) / 2.0
        diameter = float(np.linalg.norm(hi - lo)) or 0.3
        direction = np.array([1.0, -1.2, 0.9])
        direction /= np.linalg.norm(direction)
        cam.look_at = centre
        cam.position = centre + 1.6 * diameter * direction
        cam.look_at = centre


ClickHandler = Callable[[viser.SceneClickEvent], None]


class SceneClicks:
    """Who hears clicks in the 3D view: the panel that armed a click mode last.

    viser is asked for clicks only while some panel listens (a click listener changes how the
    browser handles the mouse); every click runs as a guarded callback of the tab.
    """

    def __init__(
        self,
        client: viser.ClientHandle,
        callback: Callable[[Callable[..., Any]], Callable[..., Any]],
        on_mode: Callable[[bool], None],
    ) -> None:
        self.client = client
        self._callback = callback
        self._on_mode = on_mode
        self._handlers: dict[str, ClickHandler] = {}
        self._listener: Callable[..., Any] | None = None

    def arm(self, owner: str, handler: ClickHandler) -> None:
        """Send the next clicks to ``handler`` (until :meth:`disarm` of ``owner``)."""
        self._handlers.pop(owner, None)
        self._handlers[owner] = handler
        self._listen()
        self._on_mode(True)

    def disarm(self, owner: str) -> None:
        """``owner`` stops listening (a no-op when it was not)."""
        if self._handlers.pop(owner, None) is not None:
            self._listen()
            self._on_mode(False)

    def is_armed(self, owner: str) -> bool:
        return owner in self._handlers

    def _listen(self) -> None:
        if self._handlers and self._listener is None:
            self._listener = self._callback(self._on_click)
            self.client.scene.on_click()(self._listener)
        elif not self._handlers and self._listener is not None:
            self.client.scene.remove_click_callback(self._listener)
            self._listener = None

    def _on_click(self, event: viser.SceneClickEvent) -> None:
        if self._handlers:
            list(self._handlers.values())[-1](event)


def scene_viewpoint(scene: SceneState | None) -> np.ndarray | None:
    """``(3,)`` the camera centre of the scene's first RGB-D view in the scene frame (the origin
    for a view without a pose: its camera frame is the scene frame), or ``None`` for a scene that
    came from a cloud file (no camera known)."""
    if scene is None or not scene.views:
        return None
    T = scene.views[0].T_world_from_camera
    return np.zeros(3) if T is None else np.array(T[:3, 3], dtype=np.float64)


def run_grim(
    query: QueryResult,
    entry_id: str | None,
    *,
    memory: SharedMemory,
    models: Models,
    viewpoint: np.ndarray | None = None,
) -> QueryResult:
    """GRIM's pipeline (:meth:`grim.Grim.predict`, the same code as ``grim-studio predict``) for
    ``query`` from the entry ``entry_id`` (``None``: the retrieval's top hit): align it, transfer
    its grasp, re-rank the candidates (sampled once per query, with ``viewpoint`` -- the scene's
    camera, :func:`scene_viewpoint` -- when the scene is an RGB-D view). Returns the query with
    its prediction."""
    from grim import Grim, GrimConfig

    grim = Grim(  # the memory as the pipeline sees it, every read under the server's lock
        memory.read(lambda st: st.index()),
        get_entry=lambda eid: memory.read(lambda st: st.get(eid)),
        backbone=models.backbone(),
        text_encoder=models.text_encoder(),
        config=GrimConfig(alpha=query.alpha),
    )
    pred = grim.predict(
        query.scene_object,
        query.task,
        task_embedding=query.task_embedding,
        candidates=query.candidates,
        exclude_objects=query.excluded_objects,
        entry_id=entry_id,
        viewpoint=viewpoint,
    )
    timings = {**query.timings_ms, **{k: float(v) for k, v in pred.timings_ms.items()}}
    return replace(query, prediction=pred, timings_ms=timings)
