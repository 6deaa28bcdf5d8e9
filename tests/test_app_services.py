"""The studio's pipeline service passes the camera of the loaded RGB-D frame as the viewpoint,
as the CLI and Grim.predict_frame do (real shipped memory and models)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from fixtures.features import efficientnet, minilm

from grim import Grim, GrimConfig
from grim.features import featurize_cloud
from grim.io import load_scene_folder
from grim_studio.app import Models, SharedMemory
from grim_studio.panels.services import run_grim, scene_viewpoint
from grim_studio.state import QueryResult, SceneState

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "examples" / "scenes" / "mug_and_bowl"


def test_the_viewpoint_is_the_camera_of_the_scene_view() -> None:
    frame = load_scene_folder(SCENE)
    posed = SceneState(cloud=frame.cloud, name="s", object_index=np.arange(10), views=(frame.view,))
    assert np.array_equal(scene_viewpoint(posed), frame.view.T_world_from_camera[:3, 3])
    unposed_view = dataclasses.replace(frame.view, T_world_from_camera=None)
    unposed = dataclasses.replace(posed, views=(unposed_view,))
    assert np.array_equal(scene_viewpoint(unposed), np.zeros(3))  # camera frame = scene frame
    assert scene_viewpoint(dataclasses.replace(posed, views=())) is None  # a cloud file
    assert scene_viewpoint(None) is None


def test_run_grim_samples_its_candidates_from_the_camera() -> None:
    frame = load_scene_folder(SCENE)
    state = SceneState(
        cloud=frame.cloud, name="s", object_index=frame.target_indices, views=(frame.view,)
    )
    obj = featurize_cloud(state.object_cloud, efficientnet(), views=list(state.views))
    emb = np.asarray(minilm().encode(["pour"])[0], dtype=np.float64)
    query = QueryResult(task="pour", alpha=0.5, scene_object=obj, task_embedding=emb)
    memory = SharedMemory(ROOT / "memory_store", read_only=True)
    models = Models(efficientnet().id, minilm().id)
    result = run_grim(query, None, memory=memory, models=models, viewpoint=scene_viewpoint(state))
    pred = result.prediction
    assert pred is not None and pred.viewpoint is not None
    assert np.array_equal(pred.viewpoint, frame.viewpoint)
    grim = Grim(
        memory.read(lambda st: st.index()),
        get_entry=lambda eid: memory.read(lambda st: st.get(eid)),
        backbone=efficientnet(),
        text_encoder=minilm(),
        config=GrimConfig(alpha=0.5),
    )
    same = grim.predict(obj, "pour", task_embedding=emb, viewpoint=frame.viewpoint)
    assert pred.candidates is not None and same.candidates is not None
    assert np.array_equal(pred.candidates.translations, same.candidates.translations)
    assert np.allclose(pred.chosen.pose, same.chosen.pose)
