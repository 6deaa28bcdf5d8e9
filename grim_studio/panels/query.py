"""Query panel: the task text and α, the retrieval ranking as a table (joint, visual and task
scores), and the choice of the entry to transfer from (the top hit or another).

Running a query featurizes the scene object (once), embeds the task, ranks the memory with
:func:`grim.retrieve.retrieve`, then aligns, samples candidates and re-ranks them for the chosen
entry with GRIM's stages; every intermediate is kept in :class:`QueryResult` for the other
panels.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import viser

from grim.errors import InputError
from grim.types import FeatureCloud, MemoryEntry
from grim_studio.draw import html_table
from grim_studio.panels.session import setv

if TYPE_CHECKING:
    from grim.align import AlignmentResult
    from grim.retrieve import RetrievalResult
    from grim_studio.panels.session import ClientSession

TABLE_ROWS = 10


@dataclass
class QueryResult:
    """One query of a tab, with every intermediate GRIM produced.

    Attributes:
        task: the task text.
        alpha: the visual weight of the retrieval.
        scene_object: the featurized scene object (scene frame).
        retrieval: the ranked memory.
        entry: the memory entry grasps are transferred from.
        alignment: its alignment to the scene object (``T_scene_from_memory`` and the trace).
        candidates: the candidate grasps on the scene object (scene frame).
        ranked: the re-ranked candidates (see :mod:`grim.transfer`), or ``None``.
        timings_ms: wall time of each stage.
    """

    task: str
    alpha: float
    scene_object: FeatureCloud
    retrieval: RetrievalResult
    entry: MemoryEntry | None = None
    alignment: AlignmentResult | None = None
    candidates: Any = None
    ranked: Any = None
    timings_ms: dict[str, float] = field(default_factory=dict)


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
        """Featurize, embed, retrieve; then transfer from the top hit."""
        from grim.retrieve import retrieve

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
            emb = enc.encode([task])[0]
        timings["embed_task"] = 1e3 * (time.perf_counter() - t0)
        t0 = time.perf_counter()
        index = session.app.memory.read(lambda s: s.index())
        excluded = [o.strip() for o in self.exclude.value.split(",") if o.strip()]
        alpha = float(self.alpha.value)
        retrieval = retrieve(
            index,
            scene_obj.mean_feature(),
            emb,
            alpha=alpha,
            exclude_objects=excluded,
            feature_model=scene_obj.feature_model,
            text_model=enc.id,
        )
        timings["retrieve"] = 1e3 * (time.perf_counter() - t0)
        result = QueryResult(
            task=task, alpha=alpha, scene_object=scene_obj, retrieval=retrieval, timings_ms=timings
        )
        session.query = result
        self._show_retrieval(result)
        self.transfer_from(retrieval.best.entry_id)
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
        self.summary.content = (
            f"Ranked **{len(r.hits)}** of {r.n_entries} entries for “{result.task}” "
            f"(α = {r.alpha:.2f}{f', {r.excluded} left out' if r.excluded else ''}). "
            f"joint = α·visual + (1−α)·task."
        )

    def _use_choice(self) -> None:
        q = self._need_query()
        labels = [hit_label(h) for h in q.retrieval.hits]
        if self.choice.value not in labels:
            raise InputError("choose one of the ranked entries")
        self.transfer_from(q.retrieval.hits[labels.index(self.choice.value)].entry_id)

    def transfer_from(self, entry_id: str) -> QueryResult:
        """Align the entry to the scene object, sample candidates and re-rank them."""
        from grim.align import align
        from grim.candidates import sample_candidates
        from grim.transfer import rerank, transfer_grasp

        session = self.session
        q = self._need_query()
        entry = session.app.memory.read(lambda s: s.get(entry_id))
        with session.busy("Aligning and transferring", f"{entry.object_name} · {entry.task}"):
            t0 = time.perf_counter()
            alignment = align(entry.cloud, q.scene_object)
            q.timings_ms["align"] = 1e3 * (time.perf_counter() - t0)
            if q.candidates is None:
                t0 = time.perf_counter()
                q.candidates = sample_candidates(
                    session.scene.object_cloud if session.scene else q.scene_object
                )
                q.timings_ms["candidates"] = 1e3 * (time.perf_counter() - t0)
            t0 = time.perf_counter()
            q.ranked = rerank(
                transfer_grasp(entry.grasp, alignment.T_scene_from_memory), q.candidates
            )
            q.timings_ms["rerank"] = 1e3 * (time.perf_counter() - t0)
        q.entry = entry
        q.alignment = alignment
        session.memory_view.show(
            entry,
            alignment.T_scene_from_memory,
            colors=session.features_panel.memory_colors(entry),
            tint=True,
        )
        session.alignment_panel.set_trace(alignment.trace)
        session.grasps_panel.set_result(q)
        session.demo_panel.query_changed()
        stages = " · ".join(f"{k} {v:.0f} ms" for k, v in q.timings_ms.items())
        self.summary.content = (
            self.summary.content.split("  \n")[0]
            + f"  \nTransferred from **{entry.id}** · {stages}"
        )
        return q

    def _need_query(self) -> QueryResult:
        if self.session.query is None:
            raise InputError("run a query first")
        q: QueryResult = self.session.query
        return q
