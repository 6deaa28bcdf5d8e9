"""Features panel, a folder of the Align tab: featurize the scene object with the image backbone
and colour the clouds by RGB or by their features' joint PCA (the alignment's feature cost
compares these features, so the colours show which parts it matches).

The features and the colour mode belong to the tab (:class:`~grim_studio.panels.services.
SceneFeatures`: the query and the demonstration featurize too); this panel shows them and sets
the mode. The PCA is fitted jointly on the scene object's and the shown memory entry's features,
so the same part of two objects gets the same colour.
"""

from __future__ import annotations

import numpy as np

from grim.errors import InputError
from grim_studio.panels.base import Panel, Services, setv
from grim_studio.panels.services import PCA, RGB
from grim_studio.state import QueryResult, SceneState

NOT_YET = "The scene object is featurized on the first query, or here."


class FeaturesPanel(Panel):
    """Controls of the *Features* folder of the Align tab."""

    title = "Features"

    def __init__(self, services: Services) -> None:
        super().__init__(services)
        gui = services.client.gui
        cb = services.callback
        self.mode = gui.add_dropdown("Colour by", (RGB, PCA), initial_value=RGB)
        self.info = gui.add_markdown(NOT_YET)
        self.featurize_button = gui.add_button("Featurize the scene object", disabled=True)
        self.mode.on_update(cb(lambda _: self._set_mode(str(self.mode.value))))
        self.featurize_button.on_click(cb(lambda _: self.featurize(force=True)))

    # ---- events ----------------------------------------------------------------------------

    def on_scene_changed(self, scene: SceneState | None) -> None:
        self.featurize_button.disabled = scene is None
        self.info.content = NOT_YET
        setv(self.mode, self.services.features.mode)  # a new object starts in RGB

    def on_query_changed(self, query: QueryResult | None) -> None:
        if query is not None:  # the query featurized the object (or reused its features)
            self._show_info()

    # ---- featurizing -----------------------------------------------------------------------

    def featurize(self, *, force: bool = False) -> None:
        """Featurize the scene object (again with ``force``) and show what came out."""
        self.services.features.ensure(force=force)
        self._show_info()
        if self.services.features.mode == PCA:
            self._recolor()

    def _show_info(self) -> None:
        features = self.services.features
        feat = features.featurized
        if feat is None:
            return
        filled = 0 if feat.feature_filled is None else int(np.count_nonzero(feat.feature_filled))
        self.info.content = (
            f"Scene object: **{len(feat):,} points × {feat.feature_dim}-d** features from "
            f"`{feat.feature_model}` in {features.seconds or 0.0:.1f} s ({filled:,} points "
            "filled from neighbours)"
        )

    # ---- colouring -------------------------------------------------------------------------

    def _set_mode(self, mode: str) -> None:
        features = self.services.features
        if mode == PCA and self.services.scene is None:
            setv(self.mode, RGB)
            raise InputError("load a scene first (Scene tab)")
        changed = features.set_mode(mode)
        setv(self.mode, mode)  # a no-op when the user chose it (no callback loop)
        if mode == PCA:
            self._show_info()
        if changed:
            self._recolor()

    def _recolor(self) -> None:
        self.services.scene_view.recolor()
        view = self.services.memory_view
        if view.entry is not None:
            view.recolor(self.services.features.memory_colors(view.entry))

    @property
    def mode_value(self) -> str:
        return self.services.features.mode
