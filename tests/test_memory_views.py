"""grim.memory.views: the views record of partial entries, and merging another real view of the
same object into an entry (registration, refusal, the merged cloud, the store's new revision)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fixtures.memory import make_entry, tree_hash
from fixtures.views import entry_from, featurized
from scipy.spatial import cKDTree

from grim.errors import FeatureMismatchError, InputError, RegistrationError
from grim.memory import (
    DEFAULT_ENTRY_POINTS,
    EntryViews,
    MemoryStore,
    ViewMergeConfig,
    entry_views,
    merge_view,
    single_view,
    thin_to_entry_budget,
    with_views,
)
from grim.memory.views import thin_to_budget
from grim.types import FeatureCloud

# ---- the views record (no data needed) -------------------------------------------------------


def test_a_single_view_is_partial_and_misses_the_side_facing_away_from_its_camera():
    pts = np.random.default_rng(0).normal(scale=0.03, size=(200, 3))
    camera = np.array([0.0, -0.5, 0.3])
    views = single_view(pts, camera)
    assert views.count == 1 and views.partial
    towards_object = -camera / np.linalg.norm(camera)
    assert float(views.unseen_side @ towards_object) > 0.95
    assert "facing away from the camera" in views.describe()


def test_cameras_on_every_side_leave_nothing_large_unseen():
    around = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.0]])
    views = EntryViews(6, around)
    assert not views.partial and views.unseen_side is None and views.unseen_fraction < 0.05
    assert "complete" in views.line()


def test_an_unknown_camera_counts_as_partial_with_an_unknown_side():
    views = single_view(np.zeros((5, 3)) + np.arange(5)[:, None], None)
    assert views.partial and views.unseen_side is None
    assert "not known" in views.describe()


def test_the_views_line_round_trips_through_the_provenance_text():
    views = EntryViews(3, np.array([[0.6, -0.8, 0.0], [0.0, 0.0, -1.0]]))
    text = with_views("captured in the lab\n[grasp corrected]", views)
    back = entry_views(text)
    assert back is not None and back.count == 3
    assert np.allclose(back.camera_directions, views.camera_directions, atol=0.01)
    # replacing keeps one views line, and the other notes
    again = with_views(text, back.added(np.array([1.0, 0.0, 0.0])))
    assert again.count("views:") == 1 and again.startswith("captured in the lab\n")
    assert entry_views(again).count == 4
    assert entry_views("no views recorded here") is None


def test_a_views_record_refuses_impossible_counts():
    with pytest.raises(InputError, match="count must be an integer >= 1"):
        EntryViews(0, np.zeros((0, 3)))
    with pytest.raises(InputError, match="2 camera directions for 1 views"):
        EntryViews(1, np.eye(3)[:2])


def test_thinning_keeps_everything_that_fits_and_prefers_low_priority_per_voxel():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 0.1, size=(5000, 3))
    assert np.array_equal(thin_to_budget(pts, np.zeros(5000), 5000), np.arange(5000))
    dup = np.vstack([pts, pts])  # every point twice; the copies have priority 0
    prio = np.r_[np.ones(5000), np.zeros(5000)]
    keep = thin_to_budget(dup, prio, 3000)
    assert 2000 < len(keep) <= 3000
    assert np.all(keep >= 5000), "a voxel kept a priority-1 point over its priority-0 twin"


def test_merge_refuses_clouds_without_features_before_registering():
    entry = make_entry(0, feature_model=None)
    with pytest.raises(InputError, match="the entry has no per-point features"):
        merge_view(entry, make_entry(1).cloud)
    with pytest.raises(InputError, match="the view has no per-point features"):
        merge_view(make_entry(1), FeatureCloud(np.zeros((10, 3)) + np.arange(10)[:, None]))


def test_merge_config_refuses_nonsense():
    with pytest.raises(InputError, match="min_fitness"):
        ViewMergeConfig(min_fitness=1.5)
    with pytest.raises(InputError, match="distances must be finite"):
        ViewMergeConfig(inlier_distance=0.0)


# ---- two real views of the TaskGrasp 018 mug -------------------------------------------------


@pytest.fixture(scope="module")
def mug(shared_data: Path) -> dict[int, tuple[Any, FeatureCloud]]:
    """Views 0 and 1 of 018_mug (each in its own frame), features lifted from their images."""
    return {i: featurized(f"mug/{i}") for i in (0, 1)}


def _coverage(points: np.ndarray, reference: np.ndarray, distance: float = 0.01) -> float:
    """Share of the fused scan's points with a cloud point within ``distance``."""
    return float(np.mean(cKDTree(points).query(reference)[0] < distance))


def _median_spacing(points: np.ndarray) -> float:
    """Median distance from a point to its nearest neighbour."""
    return float(np.median(cKDTree(points).query(points, k=2)[0][:, 1]))


@pytest.fixture(scope="module")
def merged(mug: dict[int, tuple[Any, FeatureCloud]]) -> Any:
    (v0, c0), (v1, c1) = mug[0], mug[1]
    return merge_view(entry_from(v0, c0), c1, camera_position=v1.viewpoint, note="view 1")


def test_the_second_view_is_registered_into_the_entry_frame(mug, merged):
    (v0, _), (v1, _) = mug[0], mug[1]
    T = merged.registration.T_entry_from_view
    # The fused scan mapped into each view's frame gives corresponding points in both frames.
    err = np.linalg.norm(v1.reference @ T[:3, :3].T + T[:3, 3] - v0.reference, axis=1)
    assert float(np.mean(err)) < 0.006, f"mean registration error {1e3 * err.mean():.1f} mm"
    assert merged.registration.fitness >= ViewMergeConfig().min_fitness


def test_the_merged_entry_covers_more_of_the_fused_scan_than_either_view(mug, merged):
    (v0, c0), (v1, c1) = mug[0], mug[1]
    alone = max(_coverage(c0.points, v0.reference), _coverage(c1.points, v1.reference))
    assert _coverage(merged.entry.cloud.points, v0.reference) > alone
    assert merged.new_points > 1000


def test_the_merge_keeps_the_grasp_and_every_point_s_own_feature(mug, merged):
    (v0, c0), (_, c1) = mug[0], mug[1]
    entry = entry_from(v0, c0)
    out = merged.entry
    assert out.id == entry.id and np.array_equal(out.grasp.pose, entry.grasp.pose)
    assert len(out.cloud) == merged.n_points <= max(40_000, len(c0))
    T = merged.registration.T_entry_from_view
    sources = np.vstack([c0.points, c1.points @ T[:3, :3].T + T[:3, 3]])
    source_feats = np.vstack([c0.features, c1.features])
    dist, idx = cKDTree(sources).query(out.cloud.points)
    assert dist.max() < 1e-5, "a merged point is neither an entry point nor a mapped view point"
    assert np.array_equal(out.cloud.features, source_feats[idx])
    assert out.cloud.feature_model == c0.feature_model


def test_the_merged_provenance_records_two_views_and_where_the_cameras_were(merged):
    views = entry_views(merged.entry.provenance)
    assert views is not None and views.count == 2 == merged.views.count
    assert len(views.camera_directions) == 2
    assert merged.entry.provenance.startswith("taught on taskgrasp/018_mug/0\n")
    assert "view 2 added from view 1" in merged.entry.provenance


def test_a_view_added_to_an_entry_at_the_memory_s_budget_keeps_its_density(mug):
    """An entry taught in the studio holds 1,200 points (thin_to_entry_budget): the view is
    registered as well as to the full entry, its new surface comes at the entry's spacing,
    and the same view added again is refused."""
    (v0, c0), (v1, c1) = mug[0], mug[1]
    entry = entry_from(v0, thin_to_entry_budget(c0))
    assert len(entry.cloud) == DEFAULT_ENTRY_POINTS
    out = merge_view(entry, c1, camera_position=v1.viewpoint, note="view 1")
    T = out.registration.T_entry_from_view
    err = np.linalg.norm(v1.reference @ T[:3, :3].T + T[:3, 3] - v0.reference, axis=1)
    assert float(np.mean(err)) < 0.006, f"mean registration error {1e3 * err.mean():.1f} mm"
    assert out.registration.fitness >= ViewMergeConfig().min_fitness
    assert out.new_points > 1000
    assert DEFAULT_ENTRY_POINTS < out.n_points < 2 * DEFAULT_ENTRY_POINTS  # not 7,000+
    assert _coverage(out.entry.cloud.points, v0.reference) > _coverage(
        entry.cloud.points, v0.reference
    )
    spacing = _median_spacing(entry.cloud.points)
    assert _median_spacing(out.entry.cloud.points) > 0.8 * spacing
    with pytest.raises(InputError, match="adds almost no new surface"):
        merge_view(out.entry, c1, camera_position=v1.viewpoint)


def test_a_view_of_another_object_is_refused(mug):
    (v0, c0) = mug[0]
    _, pan = featurized("pan_1")
    with pytest.raises(RegistrationError, match=r"only \d+% of its points lie within 5 mm"):
        merge_view(entry_from(v0, c0), pan)


def test_the_view_the_entry_was_taught_on_adds_nothing_and_is_refused(mug):
    (v0, c0) = mug[0]
    with pytest.raises(InputError, match="adds almost no new surface"):
        merge_view(entry_from(v0, c0), c0, camera_position=v0.viewpoint)


def test_a_view_from_another_backbone_is_refused(mug):
    (v0, c0), (_, c1) = mug[0], mug[1]
    other = FeatureCloud(c1.points, features=c1.features, feature_model="another-backbone")
    with pytest.raises(FeatureMismatchError, match="another-backbone"):
        merge_view(entry_from(v0, c0), other)


def test_the_store_adds_a_view_as_a_new_revision_and_refuses_a_bad_one(tmp_path, mug):
    (v0, c0), (v1, c1) = mug[0], mug[1]
    store = MemoryStore(tmp_path / "mem")
    first = store.add(entry_from(v0, c0))
    _, spatula = featurized("spat_1")
    before = tree_hash(tmp_path / "mem")
    with pytest.raises(RegistrationError):
        store.add_view(first.id, spatula)
    assert tree_hash(tmp_path / "mem") == before, "a refused view changed the store"
    result = store.add_view(first.id, c1, camera_position=v1.viewpoint, note="view 1")
    stored = store.get(first.id)
    assert stored.revision == result.entry.revision == 2
    assert len(stored.cloud) == result.n_points > len(c0)
    assert np.array_equal(stored.grasp.pose, first.grasp.pose)
    assert entry_views(store.provenance(first.id)).count == 2
    assert entry_views(store.provenance(first.id, revision=1)).count == 1
    assert store.verify() == []
