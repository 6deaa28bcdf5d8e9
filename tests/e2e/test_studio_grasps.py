"""The Grasps tab in a real headless Chromium (issue 13). Item 1: a wrong answer must not look
like a right one -- when the chosen grasp lies far from G_S the tab says so, and the user answers
with G_S (fitted) or with the candidate they clicked. Item 5: the grippers are readable -- solid
hands, the special grasps told apart by shape, and a legend."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from grim_studio.draw import CHOSEN_COLOR, TRANSFERRED_COLOR, gripper_mesh, gripper_outline
from grim_studio.panels.grasps import DISAGREE_ANGLE_DEG, DISAGREE_DISTANCE, GraspsPanel
from grim_studio.panels.query import QueryPanel

from .conftest import EXAMPLE
from .driver import wait_until

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

NOTICE = "The re-ranking and the memory disagree"


def _pour_query(studio: Any, prefix: str) -> tuple[Any, QueryPanel, GraspsPanel]:
    """Open the studio, load the example scene and run the query "pour" through the page;
    returns the driver and its query and grasps panels once the grasps are drawn."""
    [d] = studio(prefix)
    s = d.session
    query_panel, grasps = s.panel(QueryPanel), s.panel(GraspsPanel)
    d.select("Example", EXAMPLE)
    d.click("Load example")
    wait_until(lambda: s.scene is not None, timeout=60, what="the example scene")
    d.tab("Query")
    d.fill("Task", "pour")
    wait_until(lambda: query_panel.task.value == "pour", what="the task text")
    d.click("Run query")
    wait_until(lambda: s.query is not None and s.query.prediction is not None
               and grasps.shown_query is s.query, timeout=180, what="the query")  # fmt: skip
    return d, query_panel, grasps


def _transfer_until_disagreement(d: Any, query_panel: QueryPanel, grasps: GraspsPanel) -> str:
    """Transfer from the ranked entries, worst first (a wrong entry's G_S lands anywhere), until
    the chosen grasp lies far from G_S; the entry id. Deterministic for the shipped data."""
    s = d.session
    hits = list(s.query.retrieval.hits)
    for rank in range(len(hits), 0, -1):
        label = next(o for o in query_panel.choice.options if o.startswith(f"#{rank} "))
        d.select("Transfer from", label)
        d.click("Use this entry")
        want = hits[rank - 1].entry_id
        # the panel has drawn this query (not the one before) in full
        wait_until(
            lambda want=want: s.query.entry.id == want and grasps.shown_query is s.query,
            timeout=120,
            what=f"the transfer from {want}",
        )
        if len(grasps.ranked_grasps()) and grasps.disagrees():
            return want
    raise AssertionError("no ranked entry made the chosen grasp disagree with G_S")


def test_a_disagreement_is_shown_and_the_user_answers_with_g_s_or_a_candidate(
    studio: Any,
) -> None:
    d, query_panel, grasps = _pour_query(studio, "grasps")
    s = d.session
    # an agreeing answer shows no notice
    if not grasps.disagrees():
        assert not grasps.disagreement.visible and not grasps.use_transferred.visible

    entry = _transfer_until_disagreement(d, query_panel, grasps)
    dist, ang = grasps.disagreement_of_best()
    assert dist > DISAGREE_DISTANCE or ang > DISAGREE_ANGLE_DEG
    d.tab("Grasps")
    d.wait_text(NOTICE)
    d.wait_text(f"{1e3 * dist:.0f} mm")
    d.shot(f"disagreement-{entry}")

    # answer with G_S: the red gripper moves onto it, fitted along its closing axis only
    d.click("Answer with G_S")
    wait_until(lambda: grasps.answer is not None, what="the answer G_S")
    what, answer = grasps.answer
    gs = s.query.prediction.transferred.pose
    assert what == "the transferred grasp G_S"
    assert np.allclose(answer.pose[:3, :3], gs[:3, :3], atol=1e-9)
    moved = answer.pose[:3, 3] - gs[:3, 3]
    closing = gs[:3, 1]
    assert np.linalg.norm(moved - (moved @ closing) * closing) < 1e-6

    def red_on(pose: np.ndarray) -> bool:  # the panel redraws on its own thread
        node = grasps._nodes.get("chosen")
        return node is not None and np.allclose(node.position, pose[:3, 3], atol=1e-6)

    wait_until(lambda: red_on(answer.pose), what="the red gripper on G_S")
    d.wait_text("Answer: the transferred grasp G_S")

    # the answer button for a candidate needs a clicked candidate; then it answers with it
    k = min(3, len(grasps.ranked_grasps()) - 1)
    grasps.inspect(k)  # what a click on that gripper does (its instance index)
    wait_until(lambda: not grasps.use_clicked.disabled, what="the candidate button enabled")
    d.click("Answer with the clicked candidate")
    wait_until(lambda: grasps.answer is not None and grasps.answer[0] != what,
               what="the answer candidate")  # fmt: skip
    expect = grasps.ranked_grasps().poses()[k]
    assert grasps.answer[0] == f"candidate #{k + 1}"
    assert np.allclose(grasps.answer[1].pose, expect, atol=1e-9)
    d.wait_text(f"Answer: candidate #{k + 1}")
    d.shot("answered-with-candidate")

    # a new query starts over: no stale answer
    d.tab("Query")
    d.click("Run query")
    wait_until(lambda: grasps.answer is None, timeout=180, what="the answer to reset")


def test_grippers_are_solid_hands_told_apart_by_shape_with_a_legend(studio: Any) -> None:
    """Issue 13, item 5: candidates are solid hands on a blue-to-yellow ramp (no magenta or red),
    G_S a magenta wire outline, the chosen grasp a larger red hand with a ball on its wrist; the
    Grasps tab has a legend; one shown candidate is yellow, not the darkest colour."""
    d, query_panel, grasps = _pour_query(studio, "grasp-colours")
    s = d.session
    d.tab("Grasps")
    for text in ("Candidates:", "Chosen:", "Transferred G_S:", "Memory grasp:", "Demonstration:"):
        d.wait_text(text)
    assert "magenta wire outline" in grasps.legend.content

    nodes = {k: v for k, v in grasps._nodes.items() if k.startswith("candidates")}
    assert nodes
    plain, _ = gripper_mesh(0.04)
    for node in nodes.values():
        assert node.opacity in (None, 1.0)  # solid
        assert len(node.vertices) == len(plain)  # the hand, not the boxes
        for rgb in np.asarray(node.batched_colors):
            assert not np.allclose(rgb, TRANSFERRED_COLOR, atol=60)
            assert not np.allclose(rgb, CHOSEN_COLOR, atol=60)
    chosen, transferred = grasps._nodes["chosen"], grasps._nodes["transferred"]
    assert len(chosen.vertices) > len(plain) and chosen.opacity in (None, 1.0)  # the wrist ball
    assert len(transferred.points) == len(gripper_outline(s.query.prediction.transferred.width))

    # look at the object from the front and above, then take the picture
    centre = s.scene.object_cloud.points.astype(np.float64).mean(axis=0)
    d.set_camera(centre + np.array([0.0, -0.3, 0.22]), centre + np.array([0.0, 0.0, 0.06]))
    d.shot("grasps-legend")

    # one candidate shown: it gets the yellow (high) end of the ramp
    d.slider("Shown (best first)").focus()
    d.slider("Shown (best first)").press("Home")
    wait_until(lambda: int(grasps.count.value) == 1, what="one candidate shown")

    def one_yellow() -> bool:
        shown = [v for k, v in grasps._nodes.items() if k.startswith("candidates")]
        return len(shown) == 1 and np.asarray(shown[0].batched_colors).tolist() == [[253, 231, 37]]

    wait_until(one_yellow, what="the single candidate drawn yellow")
    d.sync()
    d.shot("one-candidate")
