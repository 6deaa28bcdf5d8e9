"""Grasps panel: the candidate grasps drawn as solid Franka hands coloured by a score (S_final,
S_task or S_geo; blue low to yellow high, with a colour bar), the transferred grasp G_S as a
magenta wire outline and the chosen grasp as a larger red hand with a ball on its wrist -- each
told apart by shape as well as hue, and named in a legend --; a click on a gripper shows its
score components, and a top-k table.

When the chosen grasp lies far from G_S (:data:`DISAGREE_DISTANCE`, :data:`DISAGREE_ANGLE_DEG`)
the re-ranking and the memory disagree, and one of them is wrong: a notice says so and offers to
answer with G_S (fitted to the surface) or with the candidate the user clicked instead.

Every score shown says its range, from the re-ranking's formula (:func:`grim.transfer.rerank`):
S_task = approach·approach_S + exp(−‖t−t_S‖²/(2σ²)) lies in [−1, 2], S_geo in [0, 1], so
S = 0.95·S_task + 0.05·S_geo lies in [−0.95, 1.95]. The grippers show only while the Query or
the Grasps tab is in use (:data:`~grim_studio.panels.base.GRASP_TABS`)."""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
import viser

from grim.candidates import GRASP_KINDS, fit_grasps, symmetric_rotation_angle
from grim.errors import InputError
from grim.gripper import DEFAULT_GRIPPER
from grim.types import Grasp
from grim_studio.draw import (
    CHOSEN_COLOR,
    DEMO_COLOR,
    MEMORY_GRASP_COLOR,
    TRANSFERRED_COLOR,
    colorbar_html,
    gripper_mesh,
    gripper_outline,
    html_table,
    legend_html,
    pose_to_wxyz_position,
    rotations_to_wxyz,
    score_colors,
)
from grim_studio.panels.base import GRASP_TABS, Panel, Services, setv
from grim_studio.state import QueryResult

SCORES = {"S_final": "s_final", "S_task": "s_task", "S_geo": "s_geo"}
CANDIDATES_NODE = "/grasps/candidates"
TRANSFERRED_NODE = "/grasps/transferred"
CHOSEN_NODE = "/grasps/chosen"
TOP_K = 10
DISAGREE_DISTANCE = 0.03
"""Metres between the chosen grasp's centre and G_S's beyond which the notice shows."""
DISAGREE_ANGLE_DEG = 30.0
"""Degrees (jaw symmetry counted) between their rotations beyond which the notice shows."""
WIDTH_BIN = 0.005
"""Candidates are drawn at their opening rounded to this (one batched mesh per bin)."""
UNIT_TERMS = {
    "s_orientation": "approach agreement with G_S",
    "s_position": "closeness to G_S",
    "antipodal": "antipodal contacts",
    "support": "pad support",
    "outside": "approach from outside",
}
"""Score terms in [0, 1] (the approach agreement in [−1, 1]) and the names a user reads."""
CHOSEN_SCALE = 1.08
"""The chosen hand is drawn this much larger, so it shows around a candidate at its pose."""
OUTLINE_PX = 4.0
"""Screen pixels: the thickness of G_S's wire outline."""
OUTLINE_SCALE = 1.14
"""G_S's outline is drawn this much larger, so it shows around the chosen hand (and the memory
grasp) at its pose instead of inside them."""
MATERIAL: Literal["standard", "toon3", "toon5"] = "toon5"
"""Five-tone shading: the hands keep their colour on lit faces (a lit standard material
washes the blue end out to pale grey)."""


def grasp_legend() -> str:
    """The legend of the Grasps tab's drawings: each gripper's colour and shape."""
    return legend_html(
        [
            ("ramp", (0, 0, 0), "Candidates:", "solid hands, blue (low score) to yellow (high)."),
            ("solid", CHOSEN_COLOR, "Chosen:", "red hand, a little larger, ball on its wrist."),
            ("outline", TRANSFERRED_COLOR, "Transferred G_S:", "magenta wire outline."),
            ("solid", MEMORY_GRASP_COLOR, "Memory grasp:", "orange hand on the memory cloud."),
            ("solid", DEMO_COLOR, "Demonstration:", "blue hand being placed (Teach tab)."),
        ]
    )


def num(x: float) -> str:
    """A range bound as text, with a real minus sign (``-0.95`` -> ``−0.95``)."""
    return f"{x:.4g}".replace("-", "−")


def score_ranges(w_task: float = 0.95, w_geo: float = 0.05) -> dict[str, str]:
    """``"lo to hi"`` of each score for the re-ranking weights: S_task in [−1, 2] (an
    approach dot product in [−1, 1] plus a Gaussian in (0, 1]), S_geo in [0, 1], S_final =
    w_task·S_task + w_geo·S_geo."""
    return {
        "S_final": f"{num(-w_task)} to {num(2 * w_task + w_geo)}",
        "S_task": "−1 to 2",
        "S_geo": "0 to 1",
    }


def describe_terms(comps: dict[str, float]) -> str:
    """The candidate's score terms in words, each with its unit or range (no raw field
    names): ``antipodal contacts 0.42 (0-1) · 260 points between the fingers · ...``."""
    parts = []
    for key, label in UNIT_TERMS.items():
        if key in comps:
            lo = "−1" if key == "s_orientation" else "0"
            parts.append(f"{label} {comps[key]:.2f} ({lo} to 1)")
    if "points_between" in comps:
        parts.append(f"{int(comps['points_between'])} points between the fingers")
    if "clearance" in comps:
        parts.append(f"clearance {1e3 * comps['clearance']:.1f} mm")
    if "contact_distance" in comps:
        parts.append(f"contact span {1e3 * comps['contact_distance']:.1f} mm")
    if "one_sided" in comps:
        parts.append(f"one finger touching: {'yes' if comps['one_sided'] > 0 else 'no'}")
    if "collision_free" in comps:
        parts.append(f"collision-free: {'yes' if comps['collision_free'] > 0 else 'no'}")
    if "kind" in comps:
        k = int(comps["kind"])
        name = GRASP_KINDS[k] if 0 <= k < len(GRASP_KINDS) else f"code {k}"
        parts.append(f"kind: {name.replace('_', ' ')}")
    known = {*UNIT_TERMS, "points_between", "clearance", "contact_distance", "one_sided"}
    known |= {"collision_free", "kind", *SCORES.values()}
    parts += [f"{k.replace('_', ' ')} {v:.3g}" for k, v in comps.items() if k not in known]
    return " · ".join(parts)


class GraspsPanel(Panel):
    """Controls of the *Grasps* tab."""

    title = "Grasps"

    def __init__(self, services: Services) -> None:
        super().__init__(services)
        self.ranked: Any = None
        self.shown_query: QueryResult | None = None  # the query whose drawing is complete
        self._shown = np.zeros(0, dtype=int)
        self.clicked: int | None = None
        self._nodes: dict[str, Any] = {}
        gui = services.client.gui
        cb = services.callback
        self.info = gui.add_markdown("Run a query (Query tab) to see the candidate grasps.")
        self.score = gui.add_dropdown("Colour by", tuple(SCORES), initial_value="S_final")
        self.count = gui.add_slider("Shown (best first)", 1, 500, 1, 5, disabled=True)
        self.colorbar = gui.add_html("")
        self.legend = gui.add_html("")
        self.show_candidates = gui.add_checkbox("Candidates", True)
        self.show_transferred = gui.add_checkbox("Transferred (magenta)", True)
        self.show_chosen = gui.add_checkbox("Chosen (red)", True)
        self.show_memory = gui.add_checkbox("Memory cloud", True)
        self.disagreement = gui.add_markdown("", visible=False)
        self.use_transferred = gui.add_button("Answer with G_S", visible=False)
        self.use_clicked = gui.add_button(
            "Answer with the clicked candidate", visible=False, disabled=True
        )
        self.answer_info = gui.add_markdown("")
        self.answer: tuple[str, Grasp] | None = None
        self.clicked_info = gui.add_markdown("")
        self.table = gui.add_html("")
        self.use_transferred.on_click(cb(lambda _: self.answer_with_transferred()))
        self.use_clicked.on_click(cb(lambda _: self.answer_with_clicked()))
        self.score.on_update(cb(lambda _: self._draw_candidates()))
        self.count.on_update(cb(lambda _: self._draw_candidates()))
        self.show_candidates.on_update(cb(lambda _: self._visibility()))
        self.show_transferred.on_update(cb(lambda _: self._visibility()))
        self.show_chosen.on_update(cb(lambda _: self._visibility()))
        self.show_memory.on_update(cb(lambda _: self._visibility()))

    # ---- events ----------------------------------------------------------------------------

    def on_query_changed(self, query: QueryResult | None) -> None:
        if query is None or query.prediction is None:
            self.clear()
        else:
            self.set_result(query)

    def on_click_mode(self, armed: bool) -> None:
        # Shown candidate grippers would hide the scene and catch the clicks. A click mode armed
        # in another tab (Scene, Teach) already hides them, and the box stays as the user left it.
        if armed and self.in_scope():
            self.show_candidates_now(False)

    # ---- results ---------------------------------------------------------------------------

    def set_result(self, q: QueryResult) -> None:
        """Draw the re-ranked candidates of a query (``shown_query`` is ``q`` once done)."""
        self.shown_query = None
        self.ranked = q.ranked
        self.clicked = None
        self.clicked_info.content = ""
        grasps = self.ranked_grasps()
        n = len(grasps)
        if n == 0:
            self.info.content = "No candidate grasp was found on the scene object."
            self._remove_all()
            self.shown_query = q
            return
        with self.services.client.atomic():
            self.count.max = max(n, 2)
            setv(self.count, min(int(self.count.value), n))
            self.count.disabled = False
            r = self.ranges()
            w_task, w_geo = float(self.ranked.w_task), float(self.ranked.w_geo)
            self.info.content = (
                f"**{n} candidates** re-ranked by S = {w_task:g}·S_task + {w_geo:g}·S_geo, "
                f"from {r['S_final']} (S_task = approach·approach_S + exp(−‖t−t_S‖²/(2σ²)), "
                f"from {r['S_task']}; S_geo from {r['S_geo']}; higher is better). "
                "The legend below names each gripper. Click a gripper for its scores."
            )
            self.legend.content = grasp_legend()
        self.answer = None
        self.answer_info.content = ""
        self._draw_special()
        self._draw_candidates()
        self._table()
        self._show_disagreement()
        self.shown_query = q

    def ranges(self) -> dict[str, str]:
        """The range of each score for the current re-ranking's weights."""
        if self.ranked is None:
            return score_ranges()
        return score_ranges(float(self.ranked.w_task), float(self.ranked.w_geo))

    def in_scope(self) -> bool:
        """Whether the tab in use shows the grippers (:data:`GRASP_TABS`)."""
        return self.services.active_tab in GRASP_TABS

    def on_tab_changed(self, tab: str) -> None:
        self._visibility()

    def ranked_grasps(self) -> Any:
        """The candidates best first (a :class:`~grim.types.GraspSet` with score fields)."""
        if self.ranked is None:
            raise InputError("run a query first")
        return self.ranked.candidates

    def disagreement_of_best(self) -> tuple[float, float]:
        """Metres and degrees between the best candidate and G_S."""
        best = self.ranked_grasps().take(0)
        gs = self.ranked.transferred.pose
        d = float(np.linalg.norm(best.translations[0] - gs[:3, 3]))
        ang = float(np.degrees(symmetric_rotation_angle(best.rotations[0], gs[:3, :3])))
        return d, ang

    def disagrees(self) -> bool:
        d, ang = self.disagreement_of_best()
        return d > DISAGREE_DISTANCE or ang > DISAGREE_ANGLE_DEG

    def _show_disagreement(self) -> None:
        far = self.ranked is not None and len(self.ranked_grasps()) > 0 and self.disagrees()
        with self.services.client.atomic():
            self.disagreement.visible = far
            self.use_transferred.visible = far
            self.use_clicked.visible = far
            self.use_clicked.disabled = self.clicked is None
            if far:
                d, ang = self.disagreement_of_best()
                self.disagreement.content = (
                    f"**⚠ The chosen grasp (red) is {1e3 * d:.0f} mm and {ang:.0f}° from the "
                    "transferred grasp G_S (magenta).** The re-ranking and the memory "
                    f"disagree (more than {1e3 * DISAGREE_DISTANCE:.0f} mm or "
                    f"{DISAGREE_ANGLE_DEG:.0f}°): look at both, then answer with G_S or click "
                    "the candidate you prefer and answer with it."
                )

    def answer_with_transferred(self) -> Grasp:
        """Make G_S, its jaws fitted to the scene surface, the answer (drawn red)."""
        if self.ranked is None:
            raise InputError("run a query first")
        gs = self.ranked.transferred
        grasp = gs
        scene = self.services.query.scene_object if self.services.query is not None else None
        if scene is not None:
            fitted = fit_grasps(scene, gs.as_set(), gripper=DEFAULT_GRIPPER)
            if float(fitted.fields["fitted"][0]) > 0:
                grasp = Grasp(fitted.poses()[0], float(fitted.widths[0]))
        self._set_answer("the transferred grasp G_S", grasp)
        return grasp

    def answer_with_clicked(self) -> Grasp:
        """Make the clicked candidate the answer (drawn red)."""
        if self.clicked is None:
            raise InputError("click a candidate gripper first")
        c = self.ranked_grasps().take(self.clicked)
        grasp = Grasp(c.poses()[0], float(c.widths[0]))
        self._set_answer(f"candidate #{self.clicked + 1}", grasp)
        return grasp

    def _set_answer(self, what: str, grasp: Grasp) -> None:
        self.answer = (what, grasp)
        self._draw_special()
        self.answer_info.content = f"**Answer: {what}** (your choice; red)."

    def clear(self) -> None:
        self.shown_query = None
        self.ranked = None
        self.answer = None
        self.answer_info.content = ""
        self.disagreement.visible = False
        self.use_transferred.visible = False
        self.use_clicked.visible = False
        self._remove_all()
        self.info.content = "Run a query (Query tab) to see the candidate grasps."
        self.table.content = ""
        self.colorbar.content = ""
        self.legend.content = ""
        self.clicked_info.content = ""
        self.count.disabled = True

    def _remove_all(self) -> None:
        for h in self._nodes.values():
            h.remove()
        self._nodes.clear()

    # ---- drawing ---------------------------------------------------------------------------

    def score_values(self) -> np.ndarray:
        grasps = self.ranked_grasps()
        key = SCORES[self.score.value]
        if key not in grasps.fields:
            raise InputError(
                f"the candidates have no {self.score.value} (fields: {', '.join(grasps.fields)})"
            )
        return np.asarray(grasps.fields[key], dtype=np.float64)

    def _draw_candidates(self) -> None:
        """The ``k`` best candidates as solid hands, one batched node per 5 mm width bin (each
        gripper drawn at its own opening, to the nearest bin), coloured by the score."""
        if self.ranked is None:
            return
        grasps = self.ranked_grasps()
        k = int(min(int(self.count.value), len(grasps)))
        self._shown = np.arange(k)
        vals = self.score_values()
        shown_vals = vals[self._shown]
        lo, hi = float(shown_vals.min()), float(shown_vals.max())
        colors = score_colors(shown_vals, lo, hi)
        for key in [key for key in self._nodes if key.startswith("candidates")]:
            self._nodes.pop(key).remove()
        bins = np.round(grasps.widths[self._shown] / WIDTH_BIN).astype(int)
        for b in np.unique(bins):
            members = self._shown[bins == b]
            verts, faces = gripper_mesh(
                float(np.clip(b * WIDTH_BIN, 0.0, DEFAULT_GRIPPER.max_width))
            )
            handle = self.services.client.scene.add_batched_meshes_simple(
                f"{CANDIDATES_NODE}/w{int(b)}",
                verts,
                faces,
                batched_wxyzs=rotations_to_wxyz(grasps.rotations[members]),
                batched_positions=grasps.translations[members],
                batched_colors=colors[bins == b],
                material=MATERIAL,
                visible=bool(self.show_candidates.value) and self.in_scope(),
                cast_shadow=False,
                receive_shadow=False,
            )
            handle.on_click(self.services.callback(self._click_handler(members)))
            self._nodes[f"candidates/w{int(b)}"] = handle
        self.colorbar.content = colorbar_html(
            f"{self.score.value} of the {k} shown candidates "
            f"(it ranges from {self.ranges()[str(self.score.value)]})",
            lo,
            hi,
        )

    def _click_handler(self, members: np.ndarray) -> Any:
        def on_click(event: viser.SceneNodePointerEvent) -> None:
            idx = event.instance_index
            if idx is not None and 0 <= idx < len(members):
                self.inspect(int(members[idx]))

        return on_click

    def _draw_special(self) -> None:
        """The transferred grasp G_S as a magenta wire outline of the hand, and the chosen
        grasp as a solid red hand, a bit larger (so it shows around a candidate at the same
        pose) with a ball on its wrist: told apart by shape, not only by hue."""
        transferred = self.ranked.transferred
        best = self.ranked_grasps().take(0)
        chosen_pose, chosen_width = best.poses()[0], float(best.widths[0])
        if self.answer is not None:
            chosen_pose, chosen_width = self.answer[1].pose, self.answer[1].width
        scene = self.services.client.scene
        for key in ("transferred", "chosen"):
            old = self._nodes.get(key)  # kept in the dict until replaced: readers on other
            if old is not None:  # threads never find the key missing
                old.remove()
        wxyz, pos = pose_to_wxyz_position(transferred.pose)
        self._nodes["transferred"] = scene.add_line_segments(
            TRANSFERRED_NODE,
            gripper_outline(transferred.width),
            TRANSFERRED_COLOR,
            thickness=OUTLINE_PX,
            thickness_units="screen",
            scale=OUTLINE_SCALE,
            wxyz=wxyz,
            position=pos,
            visible=bool(self.show_transferred.value) and self.in_scope(),
        )
        verts, faces = gripper_mesh(chosen_width, marker=True)
        wxyz, pos = pose_to_wxyz_position(chosen_pose)
        self._nodes["chosen"] = scene.add_mesh_simple(
            CHOSEN_NODE,
            verts,
            faces,
            color=CHOSEN_COLOR,
            wxyz=wxyz,
            position=pos,
            scale=CHOSEN_SCALE,
            material=MATERIAL,
            visible=bool(self.show_chosen.value) and self.in_scope(),
        )

    def show_candidates_now(self, visible: bool) -> None:
        """Show or hide the candidate grippers (and tick the box accordingly)."""
        setv(self.show_candidates, visible)
        self._visibility()

    def _visibility(self) -> None:
        """Each drawing as its box says, and only while a tab of :data:`GRASP_TABS` is in use
        (the memory cloud follows its own tabs)."""
        scope = self.in_scope()
        for key, box in (
            ("transferred", self.show_transferred),
            ("chosen", self.show_chosen),
        ):
            if key in self._nodes:
                self._nodes[key].visible = bool(box.value) and scope
        for key, node in self._nodes.items():
            if key.startswith("candidates"):
                node.visible = bool(self.show_candidates.value) and scope
        self.services.memory_view.set_wanted(bool(self.show_memory.value))

    # ---- inspection ------------------------------------------------------------------------

    def inspect(self, i: int) -> dict[str, float]:
        """Show (and return) the score components of candidate ``i`` (0 = best)."""
        grasps = self.ranked_grasps()
        if not 0 <= i < len(grasps):
            raise InputError(f"candidate {i} is outside 0..{len(grasps) - 1}")
        self.clicked = i
        self.use_clicked.disabled = False
        comps = {k: float(v[i]) for k, v in grasps.fields.items()}
        t = grasps.translations[i]
        d = float(np.linalg.norm(t - self.ranked.transferred.pose[:3, 3]))
        r = self.ranges()
        main = " · ".join(
            f"{label} **{comps[key]:.3f}** ({r[label]})"
            for label, key in SCORES.items()
            if key in comps
        )
        rest = describe_terms(comps)
        self.clicked_info.content = (
            f"Candidate **#{i + 1}** · {main}  \n"
            f"{1e3 * d:.1f} mm from the transferred grasp · width {1e3 * grasps.widths[i]:.1f} mm"
            + (f"  \n{rest}" if rest else "")
        )
        return comps

    def _table(self) -> None:
        grasps = self.ranked_grasps()
        f = grasps.fields
        t_s = self.ranked.transferred.pose[:3, 3]
        rows = []
        for i in range(min(TOP_K, len(grasps))):
            rows.append(
                (
                    i + 1,
                    *(f"{f[key][i]:.3f}" if key in f else "-" for key in SCORES.values()),
                    f"{1e3 * np.linalg.norm(grasps.translations[i] - t_s):.1f}",
                    f"{1e3 * grasps.widths[i]:.0f}",
                )
            )
        r = self.ranges()
        self.table.content = html_table(
            ("#", *(f"{k} ({r[k]})" for k in SCORES), "mm to G_S", "width mm"), rows, highlight=0
        )
