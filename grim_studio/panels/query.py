"""Query panel: the task text and α, the retrieval ranking as a table (joint, visual and task
scores), and the choice of the entry to transfer from (the top hit or another).

A query runs GRIM's pipeline (:meth:`grim.pipeline.Grim.predict`) on the featurized scene
object -- the same code as ``grim-studio predict`` -- and keeps its :class:`Prediction` (the
retrieval, the alignment trace, the transferred grasp, the ranked candidates) for the other
panels. Choosing another entry re-runs it with ``entry_id`` and the same candidates.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import viser

from grim.errors import InputError
from grim.types import FeatureCloud, GraspSet, MemoryEntry
from grim_studio.draw import html_table
from grim_studio.panels.session import setv

if TYPE_CHECKING:
    from grim.align import AlignmentResult
    from grim.pipeline import Prediction
    from grim.retrieve import RetrievalResult
    from grim.transfer import RankedGrasps
    from grim_studio.panels.session import ClientSession

TABLE_ROWS = 10


@dataclass
class QueryResult:
    """One query of a tab.

    Attributes:
        task: the task text.
        alpha: the visual weight of the retrieval.
        scene_object: the featurized scene object (scene frame).
        task_embedding: ``(E,)`` the task's embedding (reused when another entry is chosen).
        excluded_objects: object names the retrieval left out.
        prediction: the pipeline's :class:`~grim.pipeline.Prediction` for the entry in use.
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


def hit_label(hit: Any) -> str:
    return f"#{hit.rank + 1} {hit.entry_id} · {hit.object_name} · {hit.task}"


class QueryPanel:
    """Controls of the *Query* tab."""

    def __init__(self, session: ClientSession) -> None:
        self.session = session
        gui = session.client.gui
        cb = session.callback
        self.task = gui.add_text(
            "Task", session.app.config.task, hint="What the grasp is for, e.g. 'pour'"
        )
        self.alpha = gui.add_slider("α (visual weight)", 0.0, 1.0, 0.05, 0.5)
        self.exclude = gui.add_text(
            "Leave out objects", "", hint="Comma-separated object names (held-out-object test)"
        )
        self.run_button = gui.add_button("Run query", icon=viser.Icon.SEARCH, disabled=True)
        self.summary = gui.add_markdown("Load a scene, type a task and run the query.")
        self.table = gui.add_html("")
        self.choice = gui.add_dropdown("Transfer from", ("(run a query first)",), disabled=True)
        self.use_button = gui.add_button("Use this entry", disabled=True)
        self._ranking_note = ""
        self._transfer_note = ""
        self.run_button.on_click(cb(lambda _: self.run_query()))
        self.use_button.on_click(cb(lambda _: self._use_choice()))

    def suggest(self, tasks: tuple[str, ...], description: str = "") -> None:
        """Tasks suggested by an example scene: the first fills an empty task field."""
        if tasks and not self.task.value.strip():
            setv(self.task, tasks[0])
        hint = f"Suggested tasks: {', '.join(f'*{t}*' for t in tasks)}." if tasks else ""
        self.summary.content = " ".join(p for p in (description, hint, "Run the query.") if p)

    def scene_changed(self) -> None:
        self.run_button.disabled = self.session.scene is None
        self.table.content = ""
        self.summary.content = (
            "Load a scene, type a task and run the query."
            if self.session.scene is None
            else "Type a task and run the query."
        )
        self.choice.options = ("(run a query first)",)
        self.choice.disabled = True
        self.use_button.disabled = True

    # ---- running ---------------------------------------------------------------------------

    def run_query(self) -> QueryResult:
        """Featurize the scene object (once) and embed the task, then run GRIM from the top hit."""
        import time

        session = self.session
        task = self.task.value.strip()
        if not task:
            raise InputError("task: type what the grasp is for (e.g. 'pour', 'hand over')")
        if session.scene is None:
            raise InputError("load a scene first (Scene tab)")
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        scene_obj = session.features_panel.ensure_featurized()
        timings["featurize"] = 1e3 * (time.perf_counter() - t0)
        models = session.app.models
        t0 = time.perf_counter()
        enc = models.text_encoder()
        with models.lock:
            emb = np.asarray(enc.encode([task])[0], dtype=np.float64)
        timings["embed"] = 1e3 * (time.perf_counter() - t0)
        excluded = tuple(o.strip() for o in self.exclude.value.split(",") if o.strip())
        result = QueryResult(
            task=task,
            alpha=float(self.alpha.value),
            scene_object=scene_obj,
            task_embedding=emb,
            excluded_objects=excluded,
            timings_ms=timings,
        )
        session.query = result
        self._ranking_note = ""
        self.transfer_from(None)
        self._show_retrieval(result)
        return result

    def _show_retrieval(self, result: QueryResult) -> None:
        r = result.retrieval
        rows = [
            (
                h.rank + 1,
                h.entry_id,
                h.task,
                f"{h.joint:.3f}",
                f"{h.visual:.3f}",
                f"{h.task_score:.3f}",
            )
            for h in r.hits[:TABLE_ROWS]
        ]
        self.table.content = html_table(
            ("#", "entry", "task", "joint", "visual", "task sim."), rows, highlight=0
        )
        labels = tuple(hit_label(h) for h in r.hits)
        self.choice.options = labels
        setv(self.choice, labels[0])
        self.choice.disabled = False
        self.use_button.disabled = False
        self._ranking_note = (
            f"Ranked **{len(r.hits)}** of {r.n_entries} entries for “{result.task}” "
            f"(α = {r.alpha:.2f}{f', {r.excluded} left out' if r.excluded else ''}). "
            f"joint = α·visual + (1−α)·task."
        )
        self.summary.content = self._ranking_note + "  \n" + self._transfer_note

    def _use_choice(self) -> None:
        q = self._need_query()
        labels = [hit_label(h) for h in q.retrieval.hits]
        if self.choice.value not in labels:
            raise InputError("choose one of the ranked entries")
        self.transfer_from(q.retrieval.hits[labels.index(self.choice.value)].entry_id)

    def transfer_from(self, entry_id: str | None) -> QueryResult:
        """Run GRIM with the entry ``entry_id`` (``None``: the retrieval's top hit): align it,
        transfer its grasp, re-rank the candidates (sampled once per query)."""
        from grim.pipeline import Grim, GrimConfig

        session = self.session
        q = self._need_query()
        models = session.app.models
        memory = session.app.memory
        grim = Grim(  # the memory as the pipeline sees it, every read under the server's lock
            memory.read(lambda st: st.index()),
            get_entry=lambda eid: memory.read(lambda st: st.get(eid)),
            backbone=models.backbone(),
            text_encoder=models.text_encoder(),
            config=GrimConfig(alpha=q.alpha),
        )
        what = "the top hit" if entry_id is None else entry_id
        with session.busy("Aligning and transferring", f"from {what}"):
            pred = grim.predict(
                q.scene_object,
                q.task,
                task_embedding=q.task_embedding,
                candidates=q.candidates,
                exclude_objects=q.excluded_objects,
                entry_id=entry_id,
            )
        q.prediction = pred
        q.timings_ms.update({k: float(v) for k, v in pred.timings_ms.items()})
        entry = pred.entry
        session.memory_view.show(
            entry,
            pred.T_scene_from_memory,
            colors=session.features_panel.memory_colors(entry),
            tint=True,
        )
        session.alignment_panel.set_trace(pred.alignment.trace)
        session.grasps_panel.set_result(q)
        session.demo_panel.query_changed()
        keys = ("featurize", "embed", "retrieval", "align", "candidates", "rerank")
        stages = " · ".join(f"{k} {q.timings_ms[k]:.0f} ms" for k in keys if k in q.timings_ms)
        note = " ".join(pred.notes)
        self._transfer_note = f"Transferred from **{entry.id}** · {stages}" + (
            f"  \n{note}" if note else ""
        )
        self.summary.content = self._ranking_note + "  \n" + self._transfer_note
        return q

    def _need_query(self) -> QueryResult:
        if self.session.query is None:
            raise InputError("run a query first")
        q: QueryResult = self.session.query
        return q
