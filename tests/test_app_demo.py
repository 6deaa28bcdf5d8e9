"""The Teach tab's *Save as new entry* (grim_studio.panels.demo) on a real studio server driven
by a WebSocket client as a page drives it: a real query on the mug_and_bowl example fills the
task with the short task it names, and the saved entry holds the shipped entries' point budget,
every kept point with its own colour and feature, the grasp as placed."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fixtures import ROOT
from fixtures.studio_client import Client, wait_for
from scipy.spatial import cKDTree

from grim.memory import DEFAULT_ENTRY_POINTS, MemoryStore, camera_direction, entry_views
from grim_studio.app import Models, StudioApp, create_app
from grim_studio.panels.demo import DemoPanel, view_camera
from grim_studio.panels.query import QueryPanel
from grim_studio.panels.scene import ScenePanel

SENTENCE = "pour water from the mug"


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[StudioApp]:
    """A studio on a copy of the shipped memory, with the real default models."""
    mem = tmp_path_factory.mktemp("demo") / "memory"
    shutil.copytree(ROOT / "memory_store", mem)
    studio = create_app(
        mem,
        port=0,
        examples_dir=ROOT / "examples" / "scenes",
        models=Models(None, None),
        max_display_points=5000,
        poll_interval_s=0.2,
    )
    yield studio
    studio.stop()


@pytest.fixture(scope="module")
def taught(app: StudioApp) -> Iterator[tuple[Client, Any]]:
    """A connected tab with the mug_and_bowl example loaded, the query run and a gripper
    placed on the mug point nearest the camera."""
    client = Client(app)
    s = app.wait_for_session(timeout=60)
    scene = s.panel(ScenePanel)
    client.set(scene.example, "mug_and_bowl")
    wait_for(lambda: scene.example.value == "mug_and_bowl", "the example choice")
    client.click(scene.load_example)
    wait_for(lambda: s.scene is not None, "the scene to load", timeout=120)
    query = s.panel(QueryPanel)
    client.set(query.task, SENTENCE)
    wait_for(lambda: query.task.value == SENTENCE, "the query sentence")
    client.click(query.run_button)
    wait_for(lambda: s.query is not None and s.query.alignment is not None, "the query", 300)
    pts = s.scene.object_cloud.points
    camera = view_camera(s.scene.views[0])
    near = int(np.argmin(np.linalg.norm(pts - camera, axis=1)))
    s.callback(s.panel(DemoPanel).place_at)(near, camera)
    yield client, s
    client.close()


def save_new(client: Client, demo: DemoPanel) -> Any:
    """Press *Save as new entry* as the page does; the entry it saved."""
    n_before = len(demo.saved)
    wait_for(lambda: not demo.save_new.disabled, "the save button")
    client.click(demo.save_new)
    wait_for(lambda: len(demo.saved) > n_before, "the entry to be saved", timeout=120)
    return demo.saved[-1]


def test_a_query_fills_the_task_with_the_short_task_and_says_so(
    taught: tuple[Client, Any],
) -> None:
    _, s = taught
    demo = s.panel(DemoPanel)
    assert s.query.task == SENTENCE
    assert demo.task.value == "pour"
    assert demo.task_info.visible
    assert "Task `pour` (a task of the memory) from your query" in demo.task_info.content
    assert SENTENCE in demo.task_info.content


def test_a_saved_entry_holds_the_budget_with_each_point_s_own_colour_and_feature(
    app: StudioApp, taught: tuple[Client, Any]
) -> None:
    client, s = taught
    demo = s.panel(DemoPanel)
    client.set(demo.object_name, "mug")
    wait_for(lambda: demo.object_name.value == "mug", "the object name")
    pose = demo.pose.copy()
    saved = save_new(client, demo)
    full = s.features.ensure()  # the scene object's whole featurized cloud
    assert len(full) == len(s.scene.object_cloud) > 5 * DEFAULT_ENTRY_POINTS  # 9,583

    entry = MemoryStore(app.config.memory_dir, create=False).get(saved.id)
    assert (entry.task, entry.object_name) == ("pour", "mug")
    assert len(entry.cloud) == DEFAULT_ENTRY_POINTS
    dist, idx = cKDTree(full.points).query(entry.cloud.points)
    assert dist.max() == 0.0 and len(np.unique(idx)) == len(idx)  # distinct scene points
    assert np.array_equal(entry.cloud.features, full.features[idx])
    assert np.array_equal(entry.cloud.colors, full.colors[idx])
    assert entry.cloud.feature_model == full.feature_model
    assert np.array_equal(entry.grasp.pose, pose)
    assert entry.grasp.width == pytest.approx(float(demo.width.value))
    # the partial-view record is that of the object as the camera saw it (its whole cloud)
    views = entry_views(entry.provenance)
    assert views is not None and views.count == 1 and views.partial
    seen = camera_direction(full.points, view_camera(s.scene.views[0]))
    assert np.allclose(views.camera_directions[0], seen, atol=0.01)
    body = next(b for t, b in reversed(s.notifications) if t == "Demonstration saved")
    assert f"{DEFAULT_ENTRY_POINTS:,} points (thinned from {len(full):,})" in body


def test_a_typed_task_is_saved_as_typed_and_the_same_query_keeps_it(
    app: StudioApp, taught: tuple[Client, Any]
) -> None:
    client, s = taught
    demo = s.panel(DemoPanel)
    client.set(demo.task, "  drink  ")
    wait_for(lambda: demo.task.value == "  drink  ", "the typed task")
    wait_for(lambda: not demo.task_info.visible, "the stale line to hide")
    s.callback(s.set_query)(s.query)  # the same query again (e.g. another entry chosen)
    assert demo.task.value == "  drink  "
    entry = MemoryStore(app.config.memory_dir, create=False).get(save_new(client, demo).id)
    assert entry.task == "drink"
