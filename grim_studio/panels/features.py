"""Features panel: featurize the scene object with the image backbone (with a progress
indicator) and colour the clouds by RGB or by their features' joint PCA.

The PCA is fitted jointly on the scene object's and the shown memory entry's features
(:func:`grim.features.joint_pca` + :func:`grim.features.pca_colors`), so the same part of two
objects gets the same colour.
"""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from grim.errors import InputError
from grim.types import FeatureCloud, MemoryEntry
from grim_studio.panels.session import setv

if TYPE_CHECKING:
    from grim_studio.panels.session import ClientSession

MAX_OBJECT_POINTS = 100_000
"""A target object larger than this is almost surely the whole scene: pick the object first."""

RGB = "RGB"
PCA = "PCA features"


class FeaturesPanel:
    """Controls of the *Features* tab."""

    def __init__(self, session: ClientSession) -> None:
        self.session = session
        self._pca_cache: tuple[tuple[int, str, int], np.ndarray, np.ndarray] | None = None
        gui = session.client.gui
        cb = session.callback
        self.mode = gui.add_dropdown("Colour by", (RGB, PCA), initial_value=RGB)
        self.info = gui.add_markdown("The scene object is featurized on the first query, or here.")
        self.featurize_button = gui.add_button("Featurize the scene object", disabled=True)
        self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
        self.mode.on_update(cb(lambda _: self._set_mode(str(self.mode.value))))
        self.featurize_button.on_click(cb(lambda _: self.ensure_featurized(force=True)))
        self._mode = RGB

    # ---- featurizing -----------------------------------------------------------------------

    def scene_changed(self) -> None:
        self._pca_cache = None
        scene = self.session.scene
        self.featurize_button.disabled = scene is None
        if scene is None or scene.featurized is None:
            self.info.content = "The scene object is featurized on the first query, or here."
        if self._mode == PCA and (scene is None or scene.featurized is None):
            self._set_mode(RGB)

    def ensure_featurized(self, *, force: bool = False) -> FeatureCloud:
        """The scene object with per-point features (computed once per object)."""
        from grim.features import featurize_cloud

        scene = self.session.scene
        if scene is None:
            raise InputError("load a scene first (Scene tab)")
        if scene.featurized is not None and not force:
            return scene.featurized
        models = self.session.app.models
        obj = scene.object_cloud
        if len(obj) > MAX_OBJECT_POINTS:
            raise InputError(
                f"the target object has {len(obj):,} points -- that is the whole scene. Pick the "
                "object first (Scene tab: Find objects then click it, or a crop box)"
            )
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
            with self.session.busy("Featurizing the scene object", f"{len(obj):,} points"):
                backbone = models.backbone()
                with models.lock:
                    # Lift from the real RGB-D view(s) the scene came from, else from rendered ones.
                    feat = featurize_cloud(obj, backbone, views=list(scene.views) or None)
        finally:
            stop.set()
            ticker.join()
            setv(self.progress, 100.0)
            self.progress.visible = False
        dt = time.perf_counter() - t0
        self.session.record_time("featurize_scene", dt)
        scene.featurized = feat
        self._pca_cache = None
        filled = 0 if feat.feature_filled is None else int(np.count_nonzero(feat.feature_filled))
        self.info.content = (
            f"Scene object: **{len(feat):,} points × {feat.feature_dim}-d** features from "
            f"`{feat.feature_model}` in {dt:.1f} s ({filled:,} points filled from neighbours)"
        )
        if self._mode == PCA:
            self._apply()
        return feat

    # ---- colouring -------------------------------------------------------------------------

    def _set_mode(self, mode: str) -> None:
        if mode == PCA:
            scene = self.session.scene
            if scene is None:
                setv(self.mode, RGB)
                raise InputError("load a scene first (Scene tab)")
            self.ensure_featurized()
        changed = mode != self._mode
        self._mode = mode
        setv(self.mode, mode)  # a no-op when the user chose it (no callback loop)
        if changed:
            self._apply()

    def _apply(self) -> None:
        self.session.scene_panel.recolor()
        entry = self.session.memory_view.entry
        if entry is not None:
            self.session.memory_view.recolor(self.memory_colors(entry))

    def _joint(self, entry: MemoryEntry | None) -> tuple[np.ndarray, np.ndarray | None]:
        from grim.features import joint_pca, pca_colors

        scene = self.session.scene
        assert scene is not None and scene.featurized is not None
        feats = scene.featurized.features
        assert feats is not None
        mem = None
        if (
            entry is not None
            and entry.cloud.features is not None
            and entry.cloud.feature_dim == scene.featurized.feature_dim
        ):
            mem = entry.cloud.features
        key = (
            id(scene.featurized),
            "" if mem is None or entry is None else f"{entry.id}@{entry.revision}",
            0,
        )
        if self._pca_cache is not None and self._pca_cache[0] == key:
            return self._pca_cache[1], self._pca_cache[2]
        a3, b3, _ = joint_pca(feats, mem, 3)
        ca, cb_ = pca_colors(a3, b3)
        self._pca_cache = (key, ca, cb_ if cb_ is not None else np.zeros((0, 3), np.uint8))
        return ca, cb_

    def scene_colors(self) -> np.ndarray | None:
        """``(N, 3)`` colours of the whole scene cloud in PCA mode (object points PCA-coloured,
        the rest in faded RGB), or ``None`` for RGB."""
        scene = self.session.scene
        if self._mode != PCA or scene is None or scene.featurized is None:
            return None
        obj_colors, _ = self._joint(self.session.memory_view.entry)
        rgb = scene.cloud.colors
        if rgb is None:
            out = np.full((len(scene.cloud), 3), 190, dtype=np.uint8)
        else:  # the rest of the scene in faded RGB, so the object's PCA colours stand out
            out = (0.3 * rgb.astype(np.float64) + 0.7 * 215.0).astype(np.uint8)
        out[scene.object_index] = obj_colors
        return out

    def memory_colors(self, entry: MemoryEntry) -> np.ndarray | None:
        """PCA colours of a memory entry (joint with the scene object), or ``None`` for RGB."""
        scene = self.session.scene
        if (
            self._mode != PCA
            or scene is None
            or scene.featurized is None
            or entry.cloud.features is None
        ):
            return None
        _, mem_colors = self._joint(entry)
        return mem_colors

    @property
    def mode_value(self) -> str:
        return self._mode
