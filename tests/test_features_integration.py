"""Features meeting the rest of GRIM: refusing mixed backbones, featurizing memory entries."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures.features import efficientnet, minilm
from fixtures.memory import make_entry

from grim.errors import FeatureMismatchError, InputError
from grim.features.integration import (
    check_same_feature_model,
    featurize_entry_inputs,
    featurize_for_memory,
    refeaturize_store,
    strip_features,
)
from grim.memory import MemoryStore
from grim.types import FeatureCloud


def _cloud(model: str | None, dim: int = 8, n: int = 50, seed: int = 0) -> FeatureCloud:
    rng = np.random.default_rng(seed)
    feats = None if model is None else rng.normal(size=(n, dim)).astype(np.float32)
    return FeatureCloud(points=rng.normal(size=(n, 3)), features=feats, feature_model=model)


def test_same_model_passes_and_returns_its_id():
    assert (
        check_same_feature_model(_cloud("efficientnet-lite0"), _cloud("efficientnet-lite0", seed=1))
        == "efficientnet-lite0"
    )


def test_features_from_different_backbones_are_refused_even_at_equal_dimension():
    with pytest.raises(FeatureMismatchError, match="different models .*'dinov2:x'.*refeaturize"):
        check_same_feature_model(_cloud("efficientnet-lite0"), _cloud("dinov2:x"))


def test_a_cloud_without_features_or_with_another_dimension_is_refused():
    with pytest.raises(FeatureMismatchError, match="second cloud has no features"):
        check_same_feature_model(_cloud("m"), _cloud(None))
    with pytest.raises(FeatureMismatchError, match="different dimensions"):
        check_same_feature_model(_cloud("m", dim=8), _cloud("m", dim=9))
    with pytest.raises(InputError, match="expected a FeatureCloud"):
        check_same_feature_model(_cloud("m"), np.zeros((5, 3)))


def test_strip_features_keeps_the_geometry():
    c = make_entry(3).cloud
    s = strip_features(c)
    assert s.features is None and s.feature_model is None and s.feature_filled is None
    np.testing.assert_array_equal(s.points, c.points)
    np.testing.assert_array_equal(s.colors, c.colors)


def test_featurize_for_memory_gives_backbone_features_and_the_task_embedding():
    cloud = make_entry(5, n_points=500).cloud  # carries features of "test-backbone"
    out, emb = featurize_for_memory(
        cloud, "  pour water ", backbone=efficientnet(), text_encoder=minilm()
    )
    assert out.feature_model == "efficientnet-lite0" and out.feature_dim == 112
    np.testing.assert_array_equal(out.points, cloud.points)
    assert emb.shape == (384,) and abs(float(np.linalg.norm(emb)) - 1.0) < 1e-5
    np.testing.assert_allclose(emb, minilm().encode(["pour water"])[0])
    # already featurized by this backbone: kept as is
    again, _ = featurize_for_memory(out, "pour", backbone=efficientnet(), text_encoder=minilm())
    assert again is out
    with pytest.raises(InputError, match="task"):
        featurize_for_memory(out, " ", backbone=efficientnet(), text_encoder=minilm())


def test_the_entry_hooks_embed_the_task_with_its_object_as_every_entry_writer_does():
    from grim.retrieve import entry_task_embedding

    cloud = make_entry(7, n_points=300).cloud
    _, emb = featurize_for_memory(
        cloud, " handover ", backbone=efficientnet(), text_encoder=minilm(), object_name="mug"
    )
    want = entry_task_embedding("handover", "mug", minilm())
    np.testing.assert_allclose(emb, want, atol=1e-6)
    assert float(emb @ minilm().encode(["handover"])[0]) < 0.999  # the object changed it
    _, emb2, _ = featurize_entry_inputs(
        cloud, "handover", backbone=efficientnet(), text_encoder=minilm(), object_name="mug"
    )
    np.testing.assert_allclose(emb2, want, atol=1e-6)


def test_memory_add_hook_returns_the_text_model_id():
    cloud, emb, text_model = featurize_entry_inputs(
        make_entry(6, n_points=300).cloud, "cut", backbone=efficientnet(), text_encoder=minilm()
    )
    assert text_model == "minilm" and emb.shape == (384,)
    assert cloud.feature_model == "efficientnet-lite0"


def test_refeaturize_store_reports_progress_and_skips_what_is_done(tmp_path):
    store = MemoryStore(tmp_path / "mem")
    store.add(make_entry(1, n_points=300))
    store.add(make_entry(2, n_points=300, feature_model=None))
    seen: list[str] = []
    report = refeaturize_store(
        store, efficientnet(), n_virtual_views=2, on_entry=lambda e: seen.append(e.id)
    )
    assert sorted(report.changed) == sorted(seen) and len(seen) == 2
    assert report.feature_model == "efficientnet-lite0"
    second = refeaturize_store(store, efficientnet(), n_virtual_views=2)
    assert second.changed == () and sorted(second.skipped) == sorted(seen)
