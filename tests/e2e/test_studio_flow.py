"""The whole studio flow in a real headless Chromium (issue 5, "Done when").

load an example scene and the memory -> run a query -> the retrieval table shows -> step the
coarse slider (the memory cloud's pose on the server is that candidate's; the cloud is not
re-sent) -> click the object in click mode, move the gizmo, save -> a new entry on disk with the
clicked point within 1 cm of the gripper centre, and `memory verify` passes -> export a bundle
through the browser download and import it into an empty store -> upload a corrupt bundle: an
error notification, and the server still answers.
"""

from __future__ import annotations

import statistics
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from grim.memory import DEFAULT_ENTRY_POINTS, MemoryStore, import_bundle
from grim_studio.draw import pose_to_wxyz_position
from grim_studio.panels.alignment import AlignmentPanel
from grim_studio.panels.demo import DemoPanel
from grim_studio.panels.grasps import GraspsPanel
from grim_studio.panels.memory_view import MEMORY_NODE
from grim_studio.panels.query import QueryPanel

from .conftest import EXAMPLE
from .driver import wait_until

pytestmark = [pytest.mark.e2e, pytest.mark.slow]


def _quat_close(a: np.ndarray, b: np.ndarray, tol: float = 1e-4) -> bool:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return bool(min(np.abs(a - b).max(), np.abs(a + b).max()) < tol)


def test_query_step_teach_save_export_import_and_refuse(
    studio: Any, memory_dir: Path, metrics: dict[str, Any], tmp_path: Path
) -> None:
    [d] = studio("flow")
    app, page, s = d.app, d.page, d.session
    metrics["page_interactive_s"] = round(d.opened_s, 3)
    query_panel, alignment_panel = s.panel(QueryPanel), s.panel(AlignmentPanel)
    grasps_panel, demo_panel = s.panel(GraspsPanel), s.panel(DemoPanel)

    # ---- load the example scene and the memory ---------------------------------------
    d.select("Example", EXAMPLE)
    d.click("Load example")
    wait_until(lambda: s.scene is not None, timeout=60, what="the example scene to load")
    # The example's object mask gives the target object (the mug), not the whole frame.
    assert 1000 < len(s.scene.object_index) < len(s.scene.cloud)
    d.sync()
    d.shot("scene-loaded")
    d.tab("Memory")
    n_entries = len(MemoryStore(memory_dir).ids())
    d.wait_text(f"{n_entries} entries")
    d.shot("memory")

    # ---- run a query: the retrieval table shows ----------------------------------------
    d.tab("Query")
    d.fill("Task", "pour")
    wait_until(lambda: query_panel.task.value == "pour", what="the task text to reach the server")
    t0 = time.perf_counter()
    d.click("Run query")
    wait_until(
        lambda: s.query is not None and s.query.alignment is not None,
        timeout=180,
        what="the query",
    )
    metrics["query_total_s"] = round(time.perf_counter() - t0, 2)
    metrics["query_stages_ms"] = {k: round(v, 1) for k, v in s.query.timings_ms.items()}
    top = s.query.retrieval.best
    d.wait_text(top.entry_id)  # the ranking table in the page
    page.get_by_role("cell", name="joint").or_(
        page.get_by_text("joint", exact=True)
    ).first.wait_for()
    d.sync()
    d.shot("query-retrieval-table")
    # Transfer from another hit, then back from the top one.
    second = s.query.retrieval.hits[1]
    d.select("Transfer from", next(o for o in query_panel.choice.options if o.startswith("#2 ")))
    d.click("Use this entry")
    wait_until(lambda: s.query.entry.id == second.entry_id, timeout=120, what="the second hit")
    d.select("Transfer from", next(o for o in query_panel.choice.options if o.startswith("#1 ")))
    d.click("Use this entry")
    wait_until(lambda: s.query.entry.id == top.entry_id, timeout=120, what="the top hit again")

    # ---- step the coarse slider --------------------------------------------------------
    d.tab("Align")
    uploads_before = s.cloud_uploads(MEMORY_NODE)
    thumb = d.slider("Candidate (by cost)")
    thumb.focus()
    for _ in range(3):
        thumb.press("ArrowRight")
    wait_until(
        lambda: int(alignment_panel.coarse.value) == 3, what="the slider to reach candidate 3"
    )
    expected = alignment_panel.candidate_pose(3)
    wxyz, pos = pose_to_wxyz_position(expected)
    node = s.memory_view.handle
    wait_until(
        lambda: _quat_close(node.wxyz, wxyz) and np.allclose(node.position, pos, atol=1e-6),
        what="the memory cloud to take candidate 3's pose",
    )
    assert s.cloud_uploads(MEMORY_NODE) == uploads_before, "stepping re-sent the memory cloud"
    steps = app.timings.get("coarse_step")
    assert len(steps) >= 4
    metrics["coarse_step_ms"] = {
        "median": round(1e3 * statistics.median(steps), 2),
        "max": round(1e3 * max(steps), 2),
        "n": len(steps),
    }
    d.sync()
    d.shot("align-coarse-step3")

    # Play advances the slider on its own; Pause stops it: the player thread ends (it can
    # take no step after Pause), short of the last candidate, and the value then stays put
    # through a round trip to the browser.
    d.click("Play")
    wait_until(lambda: int(alignment_panel.coarse.value) >= 6, what="playback to advance")
    assert alignment_panel.playing
    d.click("Pause")
    wait_until(lambda: not alignment_panel.playing, what="Pause to end the player")
    paused_at = int(alignment_panel.coarse.value)
    assert paused_at < alignment_panel.coarse.max, "playback ran to the end: Pause untested"
    d.sync()
    assert int(alignment_panel.coarse.value) == paused_at, "Pause did not stop playback"
    assert s.cloud_uploads(MEMORY_NODE) == uploads_before

    # ---- grasps: click a gripper to see its score components -------------------------------
    d.tab("Grasps")
    d.slider("Shown (best first)").focus()
    d.slider("Shown (best first)").press("Home")
    wait_until(lambda: int(grasps_panel.count.value) == 1, what="one candidate shown")
    best = s.query.ranked.candidates.poses()[0]
    palm = best[:3, 3] - 0.045 * best[:3, 0]  # the palm sits 45 mm behind the grasp centre
    d.set_camera(palm - 0.35 * best[:3, 0] + np.array([0.0, 0.0, 0.05]), palm)
    d.click_world(palm)
    wait_until(lambda: grasps_panel.clicked == 0, what="the click on the best candidate")
    d.wait_text("Candidate #1")
    d.shot("grasps-clicked")

    # ---- teach: click the object, move the gizmo, save -----------------------------------
    d.tab("Teach")
    obj = s.scene.object_cloud.points.astype(np.float64)
    centre = obj.mean(axis=0)
    eye = centre + np.array([0.0, -0.45, 0.25])
    d.set_camera(eye, centre)
    # Aim at the visible surface point nearest the image centre: the object point closest
    # to the camera among those near the line of sight through the centroid.
    view_dir = (centre - eye) / np.linalg.norm(centre - eye)
    rel = obj - eye
    along = rel @ view_dir
    off = np.linalg.norm(rel - along[:, None] * view_dir, axis=1)
    near_axis = np.flatnonzero(off < 0.01)
    target = obj[near_axis[np.argmin(along[near_axis])]]
    d.click("Click on the object to place a gripper")
    wait_until(lambda: demo_panel.armed, what="click mode")
    d.sync()  # the browser must have the click listener before we click
    d.click_world(target)
    wait_until(lambda: demo_panel.pose is not None, what="the gripper to appear")
    clicked = demo_panel.clicked_point.copy()
    assert np.linalg.norm(clicked - target) < 0.005, "the click hit another point than aimed at"
    d.sync()
    d.shot("teach-gripper-placed")

    # Drag the gizmo's closing-axis (y) arrow 4 mm: it lies across the screen.
    before = demo_panel.pose.copy()
    origin, y_axis = before[:3, 3], before[:3, 1]
    grab = origin + 0.06 * y_axis  # on the y arrow of the 0.08 m gizmo
    d.drag_world(grab, grab + 0.004 * y_axis)
    wait_until(
        lambda: np.linalg.norm(demo_panel.pose[:3, 3] - before[:3, 3]) > 1e-4,
        what="the gizmo to move",
    )
    moved = float(np.linalg.norm(demo_panel.pose[:3, 3] - before[:3, 3]))
    d.sync()
    d.shot("teach-gizmo-moved")

    d.fill("Object name", "mug")
    n_before = len(MemoryStore(memory_dir).ids())
    d.click("Save as new entry")
    wait_until(lambda: demo_panel.saved, what="the demonstration to be saved")
    saved = demo_panel.saved[-1]
    d.wait_text("Demonstration saved")
    d.shot("teach-saved")

    store = MemoryStore(memory_dir, create=False)
    assert len(store.ids()) == n_before + 1
    # The same gripper as a correction of the retrieved entry: a new revision whose grasp,
    # mapped by the alignment, is the demonstrated one.
    retrieved = s.query.entry
    T = s.query.alignment.T_scene_from_memory.copy()
    demo_pose = demo_panel.pose.copy()
    d.click("Save correction of the retrieved entry")
    wait_until(lambda: len(demo_panel.saved) == 2, what="the correction to be saved")
    corrected = MemoryStore(memory_dir, create=False).get(retrieved.id)
    assert corrected.revision == retrieved.revision + 1
    # (through the alignment's memory scale, when it scaled the memory to the scene's size)
    mapped = T @ s.query.alignment.memory_grasp_pose(corrected.grasp.pose)
    assert np.allclose(mapped, demo_pose, atol=1e-6)
    assert (
        MemoryStore(memory_dir).get(retrieved.id, revision=retrieved.revision).grasp.pose.tolist()
        == retrieved.grasp.pose.tolist()
    )
    on_disk = store.get(saved.id)
    assert on_disk.source == "expert_demo"
    assert on_disk.cloud.features is not None  # thinned to the budget, like the shipped entries
    assert len(on_disk.cloud) == DEFAULT_ENTRY_POINTS < len(s.scene.object_cloud)
    gap = float(np.linalg.norm(on_disk.grasp.pose[:3, 3] - clicked))
    assert gap < 0.01, (
        f"gripper centre {1e3 * gap:.1f} mm from the clicked point (moved {1e3 * moved:.1f} mm)"
    )
    assert store.verify() == []
    from grim_studio.cli import main

    res = CliRunner().invoke(main, ["memory", "verify", "--memory", str(memory_dir)])
    assert res.exit_code == 0, res.output

    # ---- export through the browser download, import into an empty store -----------------
    d.tab("Memory")  # its Bundles folder exports what the search finds: every entry
    with page.expect_download(timeout=60_000) as dl:
        d.click("Export bundle (download)")
    bundle = tmp_path / dl.value.suggested_filename
    dl.value.save_as(bundle)
    d.shot("bundles-exported")
    fresh = MemoryStore(tmp_path / "fresh")
    imported = import_bundle(fresh, bundle)
    assert len(imported) == len(store.ids())
    assert fresh.verify() == []
    assert {fresh.get(i).task for i in imported} == {store.get(i).task for i in store.ids()}

    # ---- a corrupt upload: refused with a notification, the server still answers ---------
    corrupt = tmp_path / "corrupt.zip"
    corrupt.write_bytes(b"PK\x03\x04" + bytes(range(256)) * 8)
    d.upload("Import a bundle", corrupt)
    d.wait_text("Bundle refused")
    d.shot("bundles-corrupt-refused")
    assert len(MemoryStore(memory_dir).ids()) == n_before + 1  # nothing imported
    with urllib.request.urlopen(app.url, timeout=10) as resp:
        assert resp.status == 200
    with page.expect_download(timeout=60_000):
        d.click("Export bundle (download)")  # the tab still works after the error
