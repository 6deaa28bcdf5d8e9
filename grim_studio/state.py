"""The records one browser tab holds and its panels read: the scene and the query, and what a
tab leaves with the server when its connection drops (:class:`ParkedSession`).

Both are frozen: a panel that changes one builds a new record and hands it to the session
(``set_scene`` / ``set_query``), which tells every panel. A panel therefore never sees a record
change under it, and "what changed" is always one event.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from grim.types import FeatureCloud, GraspSet, MemoryEntry, RGBDView

if TYPE_CHECKING:
    from grim import AlignmentResult, Prediction, RankedGrasps, RetrievalResult


@dataclass(frozen=True)
class SceneState:
    """What the scene panel loaded and what the user picked as the target object.

    Attributes:
        cloud: the whole scene cloud, in the scene (= viewer world) frame.
        name: a label (file name, example name).
        object_index: ``(M,)`` indices of the target object's points in ``cloud`` (all points
            until the user picks an object).
        views: the RGB-D views the cloud came from (features are lifted from them), or ``()``.
        tasks: tasks the scene suggests (an example scene's ``scene.json``), or ``()``.
        description: what the scene shows, in a sentence (from ``scene.json``), or ``""``.
    """

    cloud: FeatureCloud
    name: str
    object_index: np.ndarray
    views: tuple[RGBDView, ...] = ()
    tasks: tuple[str, ...] = ()
    description: str = ""

    @property
    def object_cloud(self) -> FeatureCloud:
        """The target object (a subset of the scene cloud, scene frame)."""
        if len(self.object_index) == len(self.cloud):
            return self.cloud
        return self.cloud.subset(self.object_index)


@dataclass(frozen=True)
class QueryResult:
    """One query of a tab.

    Attributes:
        task: the task text.
        alpha: the visual weight of the retrieval.
        scene_object: the featurized scene object (scene frame).
        task_embedding: ``(E,)`` the task's embedding (reused when another entry is chosen).
        excluded_objects: object names the retrieval left out.
        prediction: the pipeline's :class:`~grim.Prediction` for the entry in use, or ``None``
            until GRIM ran.
        timings_ms: wall time of each stage (the studio's featurizing and embedding, then the
            pipeline's stages).
    """

    task: str
    alpha: float
    scene_object: FeatureCloud
    task_embedding: np.ndarray
    excluded_objects: tuple[str, ...] = ()
    prediction: Prediction | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def retrieval(self) -> RetrievalResult:
        assert self.prediction is not None
        return self.prediction.retrieval

    @property
    def entry(self) -> MemoryEntry | None:
        return None if self.prediction is None else self.prediction.entry

    @property
    def alignment(self) -> AlignmentResult | None:
        return None if self.prediction is None else self.prediction.alignment

    @property
    def candidates(self) -> GraspSet | None:
        return None if self.prediction is None else self.prediction.candidates

    @property
    def ranked(self) -> RankedGrasps | None:
        return None if self.prediction is None else self.prediction.ranked


@dataclass(frozen=True)
class ParkedSession:
    """A tab's state kept by the server after its connection dropped, for the same browser to
    take back when it reconnects (a viser reconnect is a new client with a new session).

    Attributes:
        scene: the scene record, or ``None``.
        query: the query record, or ``None``.
        active_tab: the tab that was in use.
        panels: each panel's :meth:`~grim_studio.panels.base.Panel.view_state`, by class name.
        parked_at: ``time.monotonic()`` when the connection dropped.
    """

    scene: SceneState | None
    query: QueryResult | None
    active_tab: str
    panels: dict[str, dict[str, Any]]
    parked_at: float

    def describe(self) -> str:
        """What comes back, in a few words (for the notice and the log)."""
        parts = []
        if self.scene is not None:
            parts.append(f"the scene {self.scene.name}")
        if self.query is not None:
            parts.append(f"the query {self.query.task!r}")
        parts.append("the fields, searches and selections of every tab")
        return ", ".join(parts[:-1]) + (" and " if len(parts) > 1 else "") + parts[-1]
