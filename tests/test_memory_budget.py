"""The point budget of a new entry: the real mug of the mug_and_bowl example thinned as the
shipped entries are (one point per 2 mm voxel, then a seeded subsample), every per-point field
following its point."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from grim.candidates.prepare import voxel_thin
from grim.errors import InputError
from grim.io import load_scene_folder
from grim.memory import (
    DEFAULT_ENTRY_POINTS,
    ENTRY_VOXEL,
    MemoryStore,
    budget_indices,
    thin_to_entry_budget,
)
from grim.types import FeatureCloud

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def mug() -> FeatureCloud:
    """The mug of the mug_and_bowl example with made-up features and normals (one row per
    point, each row naming its point, so a mismatch shows)."""
    frame = load_scene_folder(ROOT / "examples" / "scenes" / "mug_and_bowl")
    obj = frame.cloud.subset(frame.target_indices)
    n = len(obj)
    return dataclasses.replace(
        obj,
        normals=np.tile([0.0, 0.0, 1.0], (n, 1)),
        features=np.c_[np.arange(n), obj.points].astype(np.float32),
        feature_model="test-backbone",
        feature_filled=np.arange(n) % 7 == 0,
    )


def test_the_mug_is_thinned_to_the_budget_with_every_field_following_its_point(
    mug: FeatureCloud,
) -> None:
    assert len(mug) > 5 * DEFAULT_ENTRY_POINTS  # 9,583 points
    thin = thin_to_entry_budget(mug)
    assert len(thin) == DEFAULT_ENTRY_POINTS
    kept = thin.features[:, 0].astype(np.int64)  # type: ignore[index]
    assert np.all(np.diff(kept) > 0)  # distinct points, in the cloud's order
    assert np.array_equal(thin.points, mug.points[kept])
    assert np.array_equal(thin.colors, mug.colors[kept])  # type: ignore[index]
    assert np.array_equal(thin.normals, mug.normals[kept])  # type: ignore[index]
    assert np.array_equal(thin.feature_filled, mug.feature_filled[kept])  # type: ignore[index]
    assert thin.feature_model == "test-backbone"
    # at most one kept point per 2 mm voxel of the original cloud
    cells = np.floor((mug.points[kept] - mug.points.min(axis=0)) / ENTRY_VOXEL).astype(np.int64)
    assert len(np.unique(cells, axis=0)) == len(kept)


def test_the_thinning_is_seeded_and_a_small_cloud_keeps_one_point_per_voxel(
    mug: FeatureCloud,
) -> None:
    a, b = budget_indices(mug.points, rng=3), budget_indices(mug.points, rng=3)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, budget_indices(mug.points, rng=4))
    every = voxel_thin(mug.points, ENTRY_VOXEL)
    assert np.array_equal(budget_indices(mug.points, len(every)), every)  # nothing drawn


def test_the_shipped_entries_hold_the_budget() -> None:
    store = MemoryStore(ROOT / "memory_store", create=False)
    entry = store.get(store.ids()[0])
    assert len(entry.cloud) == DEFAULT_ENTRY_POINTS


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"max_points": 0}, "at least 1"),
        ({"max_points": 1.5}, "positive integer"),
        ({"max_points": True}, "positive integer"),
        ({"voxel": 0.0}, "voxel"),
        ({"voxel": float("nan")}, "voxel"),
    ],
)
def test_a_bad_budget_is_refused(mug: FeatureCloud, kwargs: dict, message: str) -> None:
    with pytest.raises(InputError, match=message):
        budget_indices(mug.points, **kwargs)


def test_bad_points_are_refused() -> None:
    with pytest.raises(InputError, match="empty"):
        budget_indices(np.zeros((0, 3)))
    with pytest.raises(InputError, match="shape"):
        budget_indices(np.zeros((4, 2)))
    with pytest.raises(InputError, match="non-finite"):
        budget_indices(np.full((4, 3), np.nan))
    with pytest.raises(InputError, match="FeatureCloud"):
        thin_to_entry_budget(np.zeros((4, 3)))  # type: ignore[arg-type]
