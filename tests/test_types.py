"""grim.types: records check their input once, hold private read-only copies, and their
transforms behave (identity changes nothing; rigid maps compose)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from grim.errors import InputError
from grim.types import (
    SOURCES,
    FeatureCloud,
    Grasp,
    GraspSet,
    MemoryEntry,
    MemoryIndex,
    RGBDView,
    check_entry_id,
)


def _rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q *= np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1
    return q


def _pose(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rotations(rng, 1)[0]
    T[:3, 3] = rng.normal(size=3)
    return T


def _grasps(rng: np.random.Generator, n: int) -> GraspSet:
    return GraspSet(
        _rotations(rng, n), rng.normal(size=(n, 3)), rng.random(n) * 0.08, {"s": rng.random(n)}
    )


# ---- FeatureCloud ----------------------------------------------------------------------------


def test_cloud_copies_its_input_and_is_read_only(rng) -> None:
    pts = rng.normal(size=(10, 3))
    cloud = FeatureCloud(pts)
    pts[0] = 99.0
    assert cloud.points[0, 0] != 99.0 and cloud.points.dtype == np.float32
    with pytest.raises(ValueError, match="read-only"):
        cloud.points[0, 0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        cloud.points = pts  # type: ignore[misc]


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"points": np.zeros((0, 3))}, r"points: needs at least 1 rows"),
        ({"points": np.zeros((5, 2))}, r"points: expected shape \(N, 3\), got \(5, 2\)"),
        ({"points": np.full((2, 3), np.nan)}, r"points: contains 6 non-finite"),
        ({"points": np.array([["a"] * 3])}, r"points: expected numbers"),
        ({"points": np.zeros((2, 3)), "colors": np.full((2, 3), 300)}, r"colors: integer colours"),
        ({"points": np.zeros((2, 3)), "colors": np.full((2, 3), -0.5)}, r"colors: float colours"),
        ({"points": np.zeros((2, 3)), "colors": np.zeros((3, 3))}, r"colors: expected shape"),
        ({"points": np.zeros((2, 3)), "features": np.ones((2, 4))}, r"without feature_model"),
        (
            {"points": np.zeros((2, 3)), "features": np.ones((2, 0)), "feature_model": "m"},
            r"feature dimension D must be at least 1",
        ),
        (
            {"points": np.zeros((2, 3)), "feature_filled": np.ones(2, bool)},
            r"feature_filled given without features",
        ),
    ],
    ids=[
        "empty",
        "2d",
        "nan",
        "strings",
        "rgb>255",
        "rgb<0",
        "rgb-rows",
        "no-model",
        "D=0",
        "fill",
    ],
)
def test_cloud_refuses_bad_input_naming_the_field(kwargs, pattern) -> None:
    with pytest.raises(InputError, match=pattern):
        FeatureCloud(**kwargs)


def test_float_colours_in_0_1_are_scaled_to_uint8() -> None:
    cloud = FeatureCloud(np.zeros((2, 3)), colors=np.array([[0.0, 0.5, 1.0], [1, 1, 1]]))
    np.testing.assert_array_equal(cloud.colors, [[0, 128, 255], [255, 255, 255]])


def test_subset_and_transform_carry_every_per_point_array(rng) -> None:
    n = 30
    cloud = FeatureCloud(
        rng.normal(size=(n, 3)),
        colors=rng.integers(0, 256, (n, 3)),
        normals=np.tile([1.0, 0, 0], (n, 1)),
        features=rng.normal(size=(n, 5)),
        feature_model="m",
        feature_filled=rng.random(n) < 0.5,
    )
    sub = cloud.subset(np.arange(n) % 3 == 0)
    assert len(sub) == 10 and sub.feature_model == "m" and sub.features.shape == (10, 5)
    T = _pose(rng)
    moved = cloud.transformed(T)
    np.testing.assert_allclose(moved.points, cloud.points @ T[:3, :3].T + T[:3, 3], atol=1e-5)
    np.testing.assert_allclose(moved.normals[0], T[:3, 0], atol=1e-6)
    np.testing.assert_array_equal(moved.features, cloud.features)
    np.testing.assert_allclose(cloud.mean_feature(), cloud.features.mean(axis=0), atol=1e-6)


def test_mean_feature_of_an_unfeaturized_cloud_says_what_to_do() -> None:
    with pytest.raises(InputError, match="featurize it first"):
        FeatureCloud(np.zeros((1, 3))).mean_feature()


# ---- GraspSet / Grasp ------------------------------------------------------------------------


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 12))
def test_transforming_a_grasp_set_by_the_identity_changes_nothing(seed: int, n: int) -> None:
    g = _grasps(np.random.default_rng(seed), n)
    same = g.transformed(np.eye(4))
    np.testing.assert_array_equal(same.rotations, g.rotations)
    np.testing.assert_array_equal(same.translations, g.translations)
    np.testing.assert_array_equal(same.widths, g.widths)
    assert set(same.fields) == set(g.fields)
    for k in g.fields:
        np.testing.assert_array_equal(same.fields[k], g.fields[k])


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_transforming_by_T_then_its_inverse_returns_the_grasps(seed: int) -> None:
    rng = np.random.default_rng(seed)
    g = _grasps(rng, 6)
    T = _pose(rng)
    back = g.transformed(T).transformed(np.linalg.inv(T))
    np.testing.assert_allclose(back.poses(), g.poses(), atol=1e-10)
    np.testing.assert_allclose(g.transformed(T).poses(), T @ g.poses(), atol=1e-12)


def test_grasp_set_axes_and_take(rng) -> None:
    g = _grasps(rng, 5)
    np.testing.assert_array_equal(g.approach, g.rotations[:, :, 0])
    np.testing.assert_array_equal(g.closing, g.rotations[:, :, 1])
    two = g.take(np.array([4, 1]))
    np.testing.assert_array_equal(two.translations, g.translations[[4, 1]])
    np.testing.assert_array_equal(two.fields["s"], g.fields["s"][[4, 1]])
    assert len(g.take(2)) == 1 and len(GraspSet.empty()) == 0


@pytest.mark.parametrize(
    ("args", "pattern"),
    [
        ((np.stack([np.eye(3), 2 * np.eye(3)]), np.zeros((2, 3)), np.zeros(2)), "not proper"),
        ((np.eye(3)[None], np.zeros((2, 3)), np.zeros(1)), r"translations: expected shape"),
        ((np.eye(3)[None], np.zeros((1, 3)), -np.ones(1)), "widths: must be non-negative"),
        ((np.eye(3)[None], np.full((1, 3), np.inf), np.zeros(1)), "non-finite"),
    ],
    ids=["not-rotation", "rows", "negative-width", "inf"],
)
def test_grasp_set_refuses_bad_arrays(args, pattern) -> None:
    with pytest.raises(InputError, match=pattern):
        GraspSet(*args)


def test_grasp_set_fields_must_be_named_and_one_per_grasp() -> None:
    with pytest.raises(InputError, match=r"fields\['s'\]: expected shape \(1\), got \(2,\)"):
        GraspSet(np.eye(3)[None], np.zeros((1, 3)), np.zeros(1), {"s": np.zeros(2)})
    with pytest.raises(InputError, match="names must be non-empty strings"):
        GraspSet(np.eye(3)[None], np.zeros((1, 3)), np.zeros(1), {"": np.zeros(1)})


def test_one_grasp_checks_its_pose_and_width(rng) -> None:
    bad_row = np.eye(4)
    bad_row[3, 0] = 1.0
    with pytest.raises(InputError, match=r"grasp pose: last row must be \[0, 0, 0, 1\]"):
        Grasp(bad_row)
    with pytest.raises(InputError, match="grasp pose: 1 matrices are not proper rotations"):
        Grasp(np.ones((4, 4)))
    with pytest.raises(InputError, match="grasp width must be a finite non-negative"):
        Grasp(np.eye(4), width=float("nan"))
    T = _pose(rng)
    g = Grasp(T, 0.05)
    np.testing.assert_allclose(g.transformed(T).pose, T @ T, atol=1e-12)
    assert len(g.as_set()) == 1 and g.as_set().widths[0] == 0.05


# ---- MemoryEntry / ids -----------------------------------------------------------------------


def _entry(**over) -> MemoryEntry:  # type: ignore[no-untyped-def]
    base = dict(
        id="mug-1",
        object_name="mug",
        task="pour",
        cloud=FeatureCloud(np.zeros((3, 3))),
        grasp=Grasp(np.eye(4)),
    )
    base.update(over)
    return MemoryEntry(**base)  # type: ignore[arg-type]


def test_memory_entry_strips_text_and_defaults_to_revision_one() -> None:
    e = _entry(task="  pour  ")
    assert e.task == "pour" and e.revision == 1 and e.source == "import"


def test_memory_entry_keeps_multiline_provenance_and_any_script() -> None:
    e = _entry(task="verter el agua — 注ぐ", provenance="line one\n\tline two\n")
    assert e.task == "verter el agua — 注ぐ" and e.provenance == "line one\n\tline two\n"
    assert _entry(task="x" * 500).task == "x" * 500  # the limit itself is allowed


@pytest.mark.parametrize(
    ("over", "pattern"),
    [
        ({"id": "../etc"}, "entry id"),
        ({"id": "-lead"}, "entry id"),
        ({"task": "   "}, "task: must be a non-empty string"),
        ({"source": "dream"}, "source: 'dream' is not one of " + ", ".join(SOURCES)),
        ({"revision": 0}, "revision: must be an integer >= 1"),
        ({"created": "yesterday"}, "created: not an ISO-8601 time"),
        ({"task_embedding": np.ones(4)}, "task_embedding given without text_model"),
        ({"cloud": np.zeros((3, 3))}, "cloud: must be a FeatureCloud"),
        ({"task": "pour\x00"}, r"task: control character '\\x00' at character 4"),
        ({"task": "pour\nwater"}, "task: control character"),
        ({"object_name": "mug\u2028"}, "object_name: control character"),
        ({"task": "pour \udcff"}, "task: not valid text .* character 5"),
        ({"task": "x" * 501}, "task: 501 characters, more than the 500 allowed"),
        ({"provenance": "ok\n\tfine\x1b[31m"}, r"provenance: control character '\\x1b'"),
        ({"provenance": 7}, "provenance: must be a string"),
        ({"text_model": "m\x00", "task_embedding": np.ones(4)}, "text_model: control character"),
        ({"cloud": FeatureCloud(np.zeros((2, 3)))}, "cloud: 2 points; .* at least 3"),
    ],
    ids=[
        "traversal",
        "dash-first",
        "blank-task",
        "source",
        "revision",
        "created",
        "emb",
        "cloud",
        "nul",
        "newline-in-task",
        "line-separator",
        "lone-surrogate",
        "too-long",
        "escape-in-provenance",
        "provenance-type",
        "text-model",
        "two-points",
    ],
)
def test_memory_entry_refuses_bad_values_listing_choices(over, pattern) -> None:
    with pytest.raises(InputError, match=pattern):
        _entry(**over)


def test_entry_ids_are_safe_file_names() -> None:
    assert check_entry_id("mug_2-b") == "mug_2-b"
    for bad in ("", "a/b", "a b", "x" * 81, "_x"):
        with pytest.raises(InputError):
            check_entry_id(bad)


# ---- RGBDView / MemoryIndex ------------------------------------------------------------------


def test_rgbd_view_checks_image_types_and_intrinsics() -> None:
    color = np.zeros((4, 5, 3), np.uint8)
    K = np.array([[10.0, 0, 2], [0, 10.0, 2], [0, 0, 1]])
    assert RGBDView(color, np.ones((4, 5)), K).shape == (4, 5)
    with pytest.raises(InputError, match="color: expected uint8 RGB"):
        RGBDView(color.astype(np.float32), np.ones((4, 5)), K)
    with pytest.raises(InputError, match=r"depth: expected shape \(4, 5\)"):
        RGBDView(color, np.ones((5, 4)), K)
    with pytest.raises(InputError, match="depth: negative depth values"):
        RGBDView(color, -np.ones((4, 5)), K)
    with pytest.raises(InputError, match="fx, fy > 0"):
        RGBDView(color, np.ones((4, 5)), np.diag([0.0, 1.0, 1.0]))


def test_memory_index_rows_must_match_the_ids() -> None:
    ok = MemoryIndex(
        ("a",), ("mug",), ("pour",), ("import",), np.zeros((1, 4)), "m", np.zeros((1, 2)), "t"
    )
    assert len(ok) == 1
    with pytest.raises(InputError, match="need 1 rows"):
        MemoryIndex(
            ("a",), ("mug",), ("pour",), ("import",), np.zeros((2, 4)), "m", np.zeros((1, 2)), "t"
        )
    with pytest.raises(InputError, match="tasks: expected 1 items"):
        MemoryIndex(("a",), ("mug",), (), ("import",), np.zeros((1, 4)), "m", np.zeros((1, 2)), "t")
