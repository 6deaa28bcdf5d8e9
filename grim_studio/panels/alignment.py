"""Alignment stepper: walk through GRIM's coarse candidates and ICP iterations.

Reads the :class:`grim.align.AlignmentTrace` of the current query; nothing is recomputed.
The coarse slider runs over the distinct candidate rotations sorted by cost (showing each one's
index in the 512-triple Euler grid, and its duplicates), the ICP slider over the iterations of
one ICP run. Every step only sets the memory cloud node's pose (``wxyz``/``position``): the
cloud itself is never re-sent.
"""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING

import numpy as np
import viser
import viser.uplot as uplot

from grim.errors import InputError
from grim_studio.panels.base import QUERY_CLOUD_TABS, Panel, Services, setv
from grim_studio.state import QueryResult

if TYPE_CHECKING:
    from grim import AlignmentTrace

PLAY_INTERVAL_S = 0.25


class AlignmentPanel(Panel):
    """Controls of the *Align* tab."""

    title = "Align"

    def __init__(self, services: Services) -> None:
        super().__init__(services)
        self.trace: AlignmentTrace | None = None
        self.order = np.zeros(0, dtype=int)
        self._rank_of = np.zeros(0, dtype=int)
        self._play_stop = threading.Event()
        self._player: threading.Thread | None = None
        gui = services.client.gui
        cb = services.callback

        self.info = gui.add_markdown("Run a query (Query tab) to see its alignment here.")
        self.active = "coarse"
        """Which slider the playback buttons drive: the one moved last."""
        with gui.add_folder("Coarse candidates"):
            self.coarse = gui.add_slider("Candidate (by cost)", 0, 1, 1, 0, disabled=True)
            self.coarse_info = gui.add_markdown("")
            self.cost_plot = gui.add_uplot(
                (np.zeros(2), np.zeros(2), np.full(2, np.nan), np.full(2, np.nan)),
                (
                    uplot.Series(label="rank"),
                    uplot.Series(label="cost", stroke="#228be6", width=1.5),
                    uplot.Series(
                        label="refined (top k)",
                        auto=False,  # NaN gaps must not enter the auto range
                        stroke="#e8590c",
                        width=0,
                        points=uplot.Series_Points(show=True, size=7, fill="#e8590c"),
                    ),
                    uplot.Series(
                        label="current",
                        auto=False,
                        stroke="#c2255c",
                        width=0,
                        points=uplot.Series_Points(show=True, size=11, fill="#c2255c"),
                    ),
                ),
                scales={"x": uplot.Scale(time=False), "y": uplot.Scale(auto=True)},
                axes=(uplot.Axis(label="candidate rank"), uplot.Axis(label="cost")),
                title="Coarse cost over candidates (orange: the top k refined by ICP)",
                aspect=1.6,
                visible=False,
            )
        with gui.add_folder("ICP refinement"):
            self.icp_start = gui.add_dropdown("ICP run from", ("-",), disabled=True)
            self.icp = gui.add_slider("Iteration", 0, 1, 1, 0, disabled=True)
            self.icp_info = gui.add_markdown("")
            self.icp_plot = gui.add_uplot(
                (np.zeros(2), np.zeros(2), np.zeros(2), np.full(2, np.nan)),
                (
                    uplot.Series(label="iteration"),
                    uplot.Series(label="fitness", stroke="#2f9e44", width=1.5, scale="fit"),
                    uplot.Series(label="RMSE (mm)", stroke="#1c7ed6", width=1.5, scale="mm"),
                    uplot.Series(
                        label="current",
                        auto=False,
                        stroke="#c2255c",
                        width=0,
                        scale="fit",
                        points=uplot.Series_Points(show=True, size=10, fill="#c2255c"),
                    ),
                ),
                scales={
                    "x": uplot.Scale(time=False),
                    "fit": uplot.Scale(auto=True),
                    "mm": uplot.Scale(auto=True),
                },
                axes=(
                    uplot.Axis(),
                    uplot.Axis(scale="fit", side=3, label="fitness"),
                    uplot.Axis(scale="mm", side=1, label="RMSE mm"),
                ),
                title="ICP fitness and RMSE",
                aspect=1.6,
                visible=False,
            )
        with gui.add_folder("Playback"):
            self.playback_info = gui.add_markdown("Drives the slider moved last (coarse).")
            self.playback = gui.add_button_group("Playback", ("Back", "Play", "Pause", "Step"))
            self.final_button = gui.add_button("Show the final pose", disabled=True)

        self.coarse.on_update(cb(lambda _: self.show_coarse(int(self.coarse.value))))
        self.icp.on_update(cb(lambda _: self.show_icp(int(self.icp.value))))
        self.icp_start.on_update(cb(self._on_icp_start))
        self.playback.on_click(cb(lambda _: self._on_playback(str(self.playback.value))))
        self.final_button.on_click(cb(lambda _: self.show_final()))

    # ---- events ----------------------------------------------------------------------------

    def on_query_changed(self, query: QueryResult | None) -> None:
        """Overlay the retrieved entry on the scene at GRIM's pose and load its trace."""
        if query is None or query.prediction is None:
            if query is None and self.services.memory_view.owner == "query":
                self.services.memory_view.hide()  # the query is dropped: so is its drawing
            self.clear()
            return
        pred = query.prediction
        self.services.memory_view.show(
            pred.entry,
            pred.T_scene_from_memory,
            colors=self.services.features.memory_colors(pred.entry),
            tint=True,
            owner="query",
            tabs=QUERY_CLOUD_TABS,
            scale=pred.alignment.memory_scale,
        )
        self.set_trace(pred.alignment.trace)
        scale = pred.alignment.memory_scale
        if scale != 1.0:
            self.info.content += (
                f"  \nThe memory object is {1 / scale:.2f}× the scene object's size: it was "
                f"aligned scaled by {scale:.2f} (drawn so), which fitted better than rigidly."
            )

    def close(self) -> None:
        self.stop_playing()

    # ---- loading a trace -------------------------------------------------------------------

    def set_trace(self, trace: AlignmentTrace) -> None:
        """Show the trace of a new alignment (the memory cloud is already drawn)."""
        self.stop_playing()
        self.trace = trace
        self.order = np.argsort(trace.costs, kind="stable")
        self._rank_of = np.empty_like(self.order)
        self._rank_of[self.order] = np.arange(len(self.order))
        n = trace.n_distinct
        n_grid = len(trace.euler_grid)
        k = len(trace.top_indices)
        if trace.icp_runs:
            start = int(self._rank_of[int(trace.top_indices[trace.icp_runs[trace.chosen].start])])
            kept = f"ICP from each; the kept run started at rank #{start}"
        else:
            kept = "ICP is off; the cheapest is kept"
        self.info.content = (
            f"**{n} distinct candidate rotations** from the {n_grid}-triple Euler grid "
            f"({n_grid - n} triples repeat another), sorted by cost. The {k} cheapest (orange) "
            f"are refined: {kept}. Length unit {1e3 * trace.scale:.1f} mm; "
            + " · ".join(f"{key} {v:.0f} ms" for key, v in trace.timings_ms.items())
        )
        with self.services.client.atomic():
            self.coarse.max = max(n - 1, 1)
            self.coarse.disabled = False
            self.cost_plot.visible = True
            ranks = np.arange(n, dtype=np.float64)
            sorted_costs = trace.costs[self.order].astype(np.float64)
            top_mask = np.isin(self.order, trace.top_indices)
            self._cost_data = (ranks, sorted_costs, np.where(top_mask, sorted_costs, np.nan))
            runs = trace.icp_runs
            if runs:
                labels = tuple(self._run_label(i) for i in range(len(runs)))
                self.icp_start.options = labels
                setv(self.icp_start, labels[trace.chosen])
                self.icp_start.disabled = False
                self.icp.disabled = False
                self.icp_plot.visible = True
            else:
                self.icp_start.options = ("(ICP off)",)
                self.icp_start.disabled = True
                self.icp.disabled = True
                self.icp_plot.visible = False
            self.final_button.disabled = False
        if runs:
            self._load_icp_run(trace.chosen, show=False)
        setv(self.coarse, 0)
        self.show_coarse(0)
        self.show_final()

    def _run_label(self, i: int) -> str:
        assert self.trace is not None
        run = self.trace.icp_runs[i]
        d = int(self.trace.top_indices[run.start])
        mark = " (chosen)" if i == self.trace.chosen else ""
        return f"start {run.start + 1}: rank #{int(self._rank_of[d])}, fitness {run.fitness[-1]:.2f}{mark}"

    def clear(self) -> None:
        """Forget the trace (the scene or the query changed)."""
        self.stop_playing()
        self.trace = None
        with self.services.client.atomic():
            self.info.content = "Run a query (Query tab) to see its alignment here."
            self.coarse_info.content = ""
            self.icp_info.content = ""
            self.coarse.disabled = True
            self.icp.disabled = True
            self.icp_start.disabled = True
            self.cost_plot.visible = False
            self.icp_plot.visible = False
            self.final_button.disabled = True

    # ---- stepping --------------------------------------------------------------------------

    def candidate_pose(self, rank: int) -> np.ndarray:
        """``T_scene_from_memory`` of the coarse candidate at ``rank`` (0 = cheapest); a top
        candidate is shown where its ICP run starts (with the translation search's offset,
        when that option is on)."""
        trace = self._need_trace()
        if not 0 <= rank < trace.n_distinct:
            raise InputError(f"candidate rank {rank} is outside 0..{trace.n_distinct - 1}")
        d = int(self.order[rank])
        top = np.flatnonzero(trace.top_indices == d)
        if top.size:
            return trace.start_transforms()[int(top[0])]
        return trace.coarse_transforms(self.order[rank : rank + 1])[0]

    def show_coarse(self, rank: int) -> None:
        """Move the memory cloud to coarse candidate ``rank`` (a pose update only)."""
        t0 = time.perf_counter()
        trace = self._need_trace()
        if int(self.coarse.value) != rank:  # move the slider; its callback comes back here
            setv(self.coarse, int(rank))
            return
        T = self.candidate_pose(rank)
        self.services.memory_view.set_pose(T)
        d = int(self.order[rank])
        grid = trace.grid_indices(d)
        deg = np.degrees(trace.euler_grid[int(trace.first_grid_index[d])])
        top = np.flatnonzero(trace.top_indices == d)
        with self.services.client.atomic():
            self.coarse_info.content = (
                f"Rank **{rank}** of {trace.n_distinct} · grid index **#{int(trace.first_grid_index[d])}**"
                + (
                    f" (= {', '.join(f'#{int(g)}' for g in grid[1:6])}{' …' if len(grid) > 6 else ''})"
                    if len(grid) > 1
                    else ""
                )
                + f"  \nroll/pitch/yaw {deg[0]:.0f}°/{deg[1]:.0f}°/{deg[2]:.0f}° · cost **{trace.costs[d]:.3f}**"
                + f" = 10·geo {trace.geo_costs[d]:.3f} + 100·feat {trace.feature_costs[d]:.4f}"
                + (f" · **top {int(top[0]) + 1}**" if top.size else "")
            )
            ranks, costs, tops = self._cost_data
            current = np.full_like(costs, np.nan)
            current[rank] = costs[rank]
            self.cost_plot.data = (ranks, costs, tops, current)
        self._set_active("coarse")
        self.services.record_time("coarse_step", time.perf_counter() - t0)

    def _on_icp_start(self, _: viser.GuiEvent) -> None:
        if self.trace is None or not self.trace.icp_runs:
            return
        options = list(self.icp_start.options)
        if self.icp_start.value in options:
            self._load_icp_run(options.index(self.icp_start.value), show=True)

    def _load_icp_run(self, i: int, *, show: bool) -> None:
        trace = self._need_trace()
        run = trace.icp_runs[i]
        self._icp_run = i
        n = run.n_iterations
        it = np.arange(n + 1, dtype=np.float64)
        self._icp_data = (it, run.fitness.astype(np.float64), 1e3 * run.rmse.astype(np.float64))
        self.icp.max = max(n, 1)
        if show:
            setv(self.icp, 0)
            self.show_icp(0)

    def show_icp(self, iteration: int) -> None:
        """Move the memory cloud to ICP iteration ``iteration`` of the selected run."""
        trace = self._need_trace()
        if not trace.icp_runs:
            return
        run = trace.icp_runs[self._icp_run]
        k = int(np.clip(iteration, 0, run.n_iterations))
        if int(self.icp.value) != k:  # move the slider; its callback comes back here
            setv(self.icp, k)
            return
        self.services.memory_view.set_pose(run.transforms[k])
        it, fit, rmse = self._icp_data
        current = np.full_like(fit, np.nan)
        current[k] = fit[k]
        with self.services.client.atomic():
            self.icp_info.content = (
                f"Iteration **{k}** of {run.n_iterations} · fitness **{run.fitness[k]:.3f}** · "
                f"RMSE **{1e3 * run.rmse[k]:.2f} mm**"
                + (" · converged" if run.converged and k == run.n_iterations else "")
            )
            self.icp_plot.data = (it, fit, rmse, current)
        self._set_active("icp")

    def show_final(self) -> None:
        """The pose GRIM kept (the chosen ICP run's last iteration, or the best coarse pose)."""
        trace = self._need_trace()
        if trace.icp_runs:
            options = list(self.icp_start.options)
            if self._icp_run != trace.chosen:
                self._load_icp_run(trace.chosen, show=False)
                setv(self.icp_start, options[trace.chosen])
            last = trace.icp_runs[trace.chosen].n_iterations
            setv(self.icp, last)
            self.show_icp(last)
        else:
            setv(self.coarse, 0)
            self.show_coarse(0)

    def _set_active(self, which: str) -> None:
        if which != self.active:
            self.active = which
            name = "coarse candidates" if which == "coarse" else "ICP iterations"
            self.playback_info.content = f"Drives the slider moved last ({name})."

    def _on_playback(self, action: str) -> None:
        if action == "Back":
            self.stop_playing()
            self.step(-1)
        elif action == "Step":
            self.stop_playing()
            self.step(+1)
        elif action == "Play":
            self.play()
        elif action == "Pause":
            self.stop_playing()

    def step(self, delta: int) -> bool:
        """One step of the active slider; ``False`` at the end."""
        self._need_trace()
        slider = self.icp if self.active == "icp" and not self.icp.disabled else self.coarse
        new = int(slider.value) + delta
        if not slider.min <= new <= slider.max:
            return False
        setv(slider, new)
        return True

    # ---- play / pause ----------------------------------------------------------------------

    def play(self) -> None:
        """Step the active slider every :data:`PLAY_INTERVAL_S` until its end or *Pause*."""
        self._need_trace()
        self.stop_playing()
        stop = threading.Event()
        self._play_stop = stop

        def one_step() -> bool:
            return not stop.is_set() and self.step(+1)

        def run() -> None:
            while not stop.wait(PLAY_INTERVAL_S):
                if not self.services.callback(one_step)():
                    break

        self._player = threading.Thread(target=run, name="grim-align-play", daemon=True)
        self._player.start()

    def stop_playing(self) -> None:
        """Stop playback (never waits for the player, which may be waiting for our lock: it
        sees the stop before its next step and ends)."""
        self._play_stop.set()

    @property
    def playing(self) -> bool:
        """Whether the player thread still runs (after :meth:`stop_playing` it ends without
        another step)."""
        return self._player is not None and self._player.is_alive()

    def _need_trace(self) -> AlignmentTrace:
        if self.trace is None:
            raise InputError("run a query first (Query tab): there is no alignment to step through")
        return self.trace
