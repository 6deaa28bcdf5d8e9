"""Grim.predict_frame: one RGB-D frame in -- the target chosen by select_target, features lifted
from the frame's own image, the camera as the sampler's viewpoint -- with the shipped memory and
the real models."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fixtures.features import efficientnet, minilm
from scipy.spatial import cKDTree

from grim.errors import InputError
from grim.features import featurize_cloud
from grim.io import load_scene_folder
from grim.memory import MemoryStore
from grim.pipeline import Grim, GrimConfig

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "examples" / "scenes" / "mug_and_bowl"


@pytest.fixture(scope="module")
def grim() -> Grim:
    store = MemoryStore(ROOT / "memory_store", create=False)
    return Grim(
        store,
        backbone=efficientnet(),
        text_encoder=minilm(),
        config=GrimConfig(n_candidates=80),
    )


@pytest.fixture(scope="module")
def frame():
    return load_scene_folder(SCENE)


def test_predict_frame_is_predict_on_the_image_featurized_target_from_the_camera(
    grim: Grim, frame
) -> None:
    pred = grim.predict_frame(frame, "drink")
    assert pred.target is not None and pred.target.source == "mask"
    assert np.array_equal(pred.target.indices, frame.target_indices)
    assert pred.viewpoint is not None and np.array_equal(pred.viewpoint, frame.viewpoint)
    # the features are those of the frame's own image (not of rendered views)
    lifted = featurize_cloud(frame.target, grim.backbone, views=[frame.view])
    assert pred.scene.feature_model == grim.backbone.id
    np.testing.assert_allclose(pred.scene.features, lifted.features, atol=1e-5)
    # the same answer as predict with the camera as viewpoint, which the sampler uses
    same = grim.predict(lifted, "drink", viewpoint=frame.viewpoint)
    assert np.allclose(same.chosen.pose, pred.chosen.pose)
    # without the camera the sampler estimates one from the cloud: not the frame's camera
    blind = grim.predict(lifted, "drink")
    assert blind.candidates is not None and blind.viewpoint_estimate is not None
    assert np.array_equal(blind.viewpoint, blind.viewpoint_estimate.centre)
    assert not np.array_equal(blind.viewpoint, frame.viewpoint)
    assert pred.candidates is not None
    assert not np.array_equal(blind.candidates.translations, pred.candidates.translations)
    # the grasp is at the target, and the extra stages are timed inside the total
    dist, _ = cKDTree(frame.target.points).query(pred.chosen.pose[:3, 3])
    assert dist < 0.03
    t = pred.timings_ms
    assert {"select_target", "featurize", "align", "candidates"} <= set(t)
    assert t["total"] >= t["select_target"] + t["featurize"] + t["align"] + t["candidates"]


def test_predict_frame_takes_its_viewpoint_from_the_frame_only(grim: Grim, frame) -> None:
    with pytest.raises(InputError, match="viewpoint: predict_frame uses the frame's camera"):
        grim.predict_frame(frame, "drink", viewpoint=np.zeros(3))
    with pytest.raises(InputError, match="frame: expected a SceneFrame"):
        grim.predict_frame(frame.cloud, "drink")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="task: must be a non-empty string"):
        grim.predict_frame(frame, "  ")
