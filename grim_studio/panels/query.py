"""Query panel: the task text and α, the retrieval ranking as a table (joint, visual and task
scores), and the choice of the entry to transfer from (the top hit or another).

A query runs GRIM's pipeline (:meth:`grim.pipeline.Grim.predict`) on the featurized scene
object -- the same code as ``grim-studio predict`` -- and keeps its :class:`Prediction` (the
retrieval, the alignment trace, the transferred grasp, the ranked candidates) for the other
panels. Choosing another entry re-runs it with ``entry_id`` and the same candidates.

*Run query* is disabled while a query runs. The task field belongs to the scene: the first scene
fills an empty field with its first suggested task, and every other scene replaces the old task
with its own first suggestion (or ``--task``).
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
import viser

from grim.errors import InputError
from grim_studio.draw import html_table
from grim_studio.panels.base import Panel, Services, setv
from grim_studio.state import QueryResult, SceneState

log = logging.getLogger(__name__)

TABLE_ROWS = 10
NO_CHOICE = ("(run a query first)",)


def hit_label(hit: Any) -> str:
    return f"#{hit.rank + 1} {hit.entry_id} · {hit.object_name} · {hit.task}"


class QueryPanel(Panel):
    """Controls of the *Query* tab."""

    title = "Query"

    def __init__(self, services: Services) -> None:
        super().__init__(services)
        gui = services.client.gui
        cb = services.callback
        self.task = gui.add_text(
            "Task", services.config.task, hint="What the grasp is for, e.g. 'pour'"
        )
        self.alpha = gui.add_slider("α (visual weight)", 0.0, 1.0, 0.05, 0.5)
        self.exclude = gui.add_text(
            "Leave out objects", "", hint="Comma-separated object names (held-out-object test)"
        )
        self.run_button = gui.add_button("Run query", icon=viser.Icon.SEARCH, disabled=True)
        self.summary = gui.add_markdown("Load a scene, type a task and run the query.")
        self.table = gui.add_html("")
        self.choice = gui.add_dropdown("Transfer from", NO_CHOICE, disabled=True)
        self.use_button = gui.add_button("Use this entry", disabled=True)
        self._scene_cloud: Any = None  # the cloud of the scene the task was chosen for
        self.run_button.on_click(cb(lambda _: self.run_query()))
        self.use_button.on_click(cb(lambda _: self._use_choice()))

    # ---- events ----------------------------------------------------------------------------

    def on_scene_changed(self, scene: SceneState | None) -> None:
        self.run_button.disabled = scene is None
        if scene is None:
            self.summary.content = "Load a scene, type a task and run the query."
            return
        if scene.cloud is not self._scene_cloud:
            # The first scene fills an empty field; another scene replaces the old task.
            first = self._scene_cloud is None
            if not first or not self.task.value.strip():
                task = scene.tasks[0] if scene.tasks else self.services.config.task
                if task or not first:
                    setv(self.task, task)
            self._scene_cloud = scene.cloud
        if scene.tasks or scene.description:
            hint = (
                f"Suggested tasks: {', '.join(f'*{t}*' for t in scene.tasks)}."
                if scene.tasks
                else ""
            )
            self.summary.content = " ".join(
                p for p in (scene.description, hint, "Run the query.") if p
            )
        else:
            self.summary.content = "Type a task and run the query."

    def on_query_changed(self, query: QueryResult | None) -> None:
        self.table.content = ""
        self.choice.options = NO_CHOICE
        self.choice.disabled = True
        self.use_button.disabled = True
        if query is None or query.prediction is None:
            return
        self._show(query)

    def view_state(self) -> dict[str, Any]:
        return {"task": str(self.task.value), "alpha": float(self.alpha.value)}

    def restore_view(self, state: dict[str, Any]) -> None:
        if isinstance(state.get("task"), str):
            setv(self.task, state["task"])
        if isinstance(state.get("alpha"), float) and 0.0 <= state["alpha"] <= 1.0:
            setv(self.alpha, state["alpha"])

    # ---- running ---------------------------------------------------------------------------

    def run_query(self) -> QueryResult:
        """Featurize the scene object (once) and embed the task, then run GRIM from the top hit
        (the button is disabled meanwhile)."""
        self.run_button.disabled = True
        try:
            result = self._run_query()
        finally:
            self.run_button.disabled = self.services.scene is None
        pred = result.prediction
        log.info(
            "client %s: ran the query %r on %s: transferred from %s",
            self.services.client.client_id,
            result.task,
            self.services.scene.name if self.services.scene is not None else "?",
            pred.entry.id if pred is not None else "-",
        )
        return result

    def _run_query(self) -> QueryResult:
        services = self.services
        task = self.task.value.strip()
        if not task:
            raise InputError("task: type what the grasp is for (e.g. 'pour', 'hand over')")
        if services.scene is None:
            raise InputError("load a scene first (Scene tab)")
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        scene_obj = services.features.ensure()
        timings["featurize"] = 1e3 * (time.perf_counter() - t0)
        models = services.models
        t0 = time.perf_counter()
        enc = models.text_encoder()
        with models.lock:
            emb = np.asarray(enc.encode([task])[0], dtype=np.float64)
        timings["embed"] = 1e3 * (time.perf_counter() - t0)
        excluded = tuple(o.strip() for o in self.exclude.value.split(",") if o.strip())
        services.set_query(
            QueryResult(
                task=task,
                alpha=float(self.alpha.value),
                scene_object=scene_obj,
                task_embedding=emb,
                excluded_objects=excluded,
                timings_ms=timings,
            )
        )
        return services.transfer_from(None)

    def _show(self, q: QueryResult) -> None:
        """The ranking (table, choice of the entry to transfer from) and the transfer's summary."""
        pred = q.prediction
        assert pred is not None
        r = q.retrieval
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
        in_use = [lab for h, lab in zip(r.hits, labels, strict=True) if h.entry_id == pred.entry.id]
        self.choice.options = labels
        setv(self.choice, in_use[0] if in_use else labels[0])
        self.choice.disabled = False
        self.use_button.disabled = False
        ranking = (
            f"Ranked **{len(r.hits)}** of {r.n_entries} entries for “{q.task}” "
            f"(α = {r.alpha:.2f}{f', {r.excluded} left out' if r.excluded else ''}). "
            f"joint = α·visual + (1−α)·task."
        )
        keys = ("featurize", "embed", "retrieval", "align", "candidates", "local", "rerank")
        stages = " · ".join(f"{k} {q.timings_ms[k]:.0f} ms" for k in keys if k in q.timings_ms)
        note = " ".join(pred.notes)
        transfer = f"Transferred from **{pred.entry.id}** · {stages}" + (
            f"  \n{note}" if note else ""
        )
        self.summary.content = ranking + "  \n" + transfer

    def _use_choice(self) -> None:
        q = self.services.query
        if q is None or q.prediction is None:
            raise InputError("run a query first")
        labels = [hit_label(h) for h in q.retrieval.hits]
        if self.choice.value not in labels:
            raise InputError("choose one of the ranked entries")
        self.services.transfer_from(q.retrieval.hits[labels.index(self.choice.value)].entry_id)
