"""grim.eval.taskgrasp: the official TaskGrasp layout is read as the TaskGrasp code reads it
(only label 1 positive, stage-1-rejected pairs dropped, held-out items from the shipped splits),
and malformed files are refused with the file and line named."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fixtures.taskgrasp_tree import N_GRASPS, OBJECTS, REJECTED, build_tree

from grim.errors import InputError, LoadError
from grim.eval import taskgrasp as tg


@pytest.fixture(scope="module")
def tree(shared_data: Path, tmp_path_factory: pytest.TempPathFactory):
    return build_tree(shared_data, tmp_path_factory.mktemp("taskgrasp"), max_points=2000)


def test_real_misc_pkl_maps_objects_to_wordnet_classes(shared_data: Path) -> None:
    misc = tg.load_misc(shared_data / "taskgrasp" / "misc.pkl")
    objects = (shared_data / "taskgrasp" / "taskgrasp_objects.txt").read_text().split()
    assert len(objects) == 190 and set(objects) == set(misc.object_to_wordnet)
    assert misc.object_to_wordnet["018_mug"] == "coffee_mug.n.01"
    assert "018_mug" in misc.class_to_instances["coffee_mug.n.01"]
    assert misc.class_aliases("003_pan") >= {"frying pan", "pan", "skillet"}
    assert misc.class_aliases("018_mug") == {"coffee mug", "mug"}
    with pytest.raises(InputError, match="not in misc.pkl"):
        misc.class_aliases("999_nothing")


def test_grasp_label_lines_parse_with_only_label_1_positive(tmp_path: Path) -> None:
    f = tmp_path / "task2_results.txt"
    f.write_text(
        "018_mug-3-pick up:1\n018_mug-0-pick up:-1\n\n018_mug-1-pick up:0\r\n"
        "018_mug-2-pick up:-2\n018_mug-3-pick up:1\n003_pan-0-pour:1\n"
    )
    labels = tg.read_grasp_labels(f)
    assert len(labels) == 5  # the repeated identical line is kept once, the blank skipped
    pairs = labels.pairs()
    assert [(p.object_id, p.task) for p in pairs] == [("018_mug", "pick up"), ("003_pan", "pour")]
    mug = pairs[0]
    assert mug.grasp_ids.tolist() == [0, 1, 2, 3]
    assert mug.raw_labels.tolist() == [-1, 0, -2, 1]
    assert mug.labels.tolist() == [False, False, False, True]


@pytest.mark.parametrize(
    ("text", "lineno"),
    [
        ("018_mug-1-pour:1\n018_mug-x-pour:1\n", 2),
        ("018_mug-1-pour:2\n", 1),
        ("018_mug-1-pour\n", 1),
        ("018_mug-1-pour:1\n\n018_mug-1-po-ur:1\n", 3),
        ("018_mug-1-pour:1\n018_mug-1-pour:-1\n", 2),  # same grasp, two labels
    ],
)
def test_malformed_grasp_label_line_names_file_and_line(
    tmp_path: Path, text: str, lineno: int
) -> None:
    f = tmp_path / "test_split.txt"
    f.write_text(text)
    with pytest.raises(LoadError, match=rf"test_split\.txt:{lineno}: "):
        tg.read_grasp_labels(f)


def test_task1_lines_parse_and_malformed_ones_name_the_line(tmp_path: Path) -> None:
    f = tmp_path / "task1_results.txt"
    f.write_text("018_mug-pick up-Weak True\n003_pan-pour-False\n")
    assert tg.read_task1_results(f) == {
        ("018_mug", "pick up"): "Weak True",
        ("003_pan", "pour"): "False",
    }
    f.write_text("018_mug-pour-True\n018_mug-pour-Maybe\n")
    with pytest.raises(LoadError, match=r"task1_results\.txt:2: .*True, Weak True"):
        tg.read_task1_results(f)
    with pytest.raises(LoadError, match="file not found"):
        tg.read_task1_results(tmp_path / "absent.txt")


def test_misc_pkl_of_the_wrong_shape_is_refused(tmp_path: Path) -> None:
    import pickle

    f = tmp_path / "misc.pkl"
    f.write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(LoadError, match="list of 4 dicts"):
        tg.load_misc(f)
    f.write_bytes(b"not a pickle")
    with pytest.raises(LoadError, match="not a readable pickle"):
        tg.load_misc(f)


def test_dataset_root_needs_the_official_folders(tmp_path: Path) -> None:
    with pytest.raises(LoadError, match="missing misc.pkl, scans, splits_final"):
        tg.TaskGraspDataset.open(tmp_path)
    with pytest.raises(LoadError, match="not a folder"):
        tg.TaskGraspDataset.open(tmp_path / "nope")


def test_test_pairs_follow_the_shipped_split_and_drop_stage1_rejections(tree) -> None:
    ds = tg.TaskGraspDataset.open(tree.root)
    assert ds.available_folds("o") == (0,)
    raw = ds.split("o", 0, "test")
    # The rejected tongs-pour pair is in the split file (25 lines of -1) ...
    assert (REJECTED[0], REJECTED[1]) in set(zip(raw.object_ids, raw.tasks, strict=True))
    # ... but not among the evaluated pairs, as in TaskGrasp's filtered metrics.
    pairs = ds.test_pairs("o", 0)
    keys = {(p.object_id, p.task) for p in pairs}
    assert REJECTED not in keys
    assert keys == {(o, t) for o in ("018_mug", "081_tongs") for t in OBJECTS[o][1]}
    for p in pairs:
        assert p.grasp_ids.tolist() == list(range(N_GRASPS))
        np.testing.assert_array_equal(p.labels, tree.positives[(p.object_id, p.task)])
    t_keys = {(p.object_id, p.task) for p in ds.test_pairs("t", 0)}
    assert t_keys == {(o, "handover") for o in OBJECTS} | {("018_mug", "pour"), ("003_pan", "pour")}


def test_held_out_settings(tree) -> None:
    ds = tg.TaskGraspDataset.open(tree.root)
    pair = ("018_mug", "drink")
    assert ds.held_out("o", pair).object_names == {"coffee mug", "mug"}
    assert ds.held_out("o", pair).tasks == frozenset()
    assert ds.held_out("t", pair).tasks == {"drink"}
    assert ds.held_out("t", pair).object_names == frozenset()
    assert ds.held_out("i", pair) == tg.HeldOut()
    with pytest.raises(InputError, match="use one of i, o, t"):
        ds.held_out("x", pair)
    with pytest.raises(InputError, match="use one of 0, 1, 2, 3"):
        ds.split("o", 7)


def test_scan_folders_hold_object_centred_grasps(tree) -> None:
    ds = tg.TaskGraspDataset.open(tree.root)
    for obj in OBJECTS:
        d = ds.scan_dir(obj)
        assert tg.scan_grasp_ids(d) == tuple(range(N_GRASPS))
        pc = np.load(d / "fused_pc_clean.npy")
        g = np.load(d / "grasps" / "0" / "grasp.npy")
        # Object-centred: grasp centres sit within the object's extent around the origin.
        centred = pc[:, :3] - pc[:, :3].mean(axis=0)
        assert np.linalg.norm(g[:3, 3]) < np.linalg.norm(centred, axis=1).max() + 0.05
    with pytest.raises(LoadError, match="scan folder"):
        ds.scan_dir("999_nothing")


def test_held_out_class_matches_free_text_names_by_whole_words(tree) -> None:
    ds = tg.TaskGraspDataset.open(tree.root)
    held = ds.held_out("o", ("003_pan", "pour"))
    names = ["Frying_Pan", "cast-iron skillet", "pan", "saucepan", "mug", "big  PAN"]
    tasks = ["pour", "pour water", "handover"]
    objs, tsks = held.excluded_names(names, tasks)
    assert objs == sorted(["Frying_Pan", "cast-iron skillet", "pan", "big  PAN"])
    assert tsks == []  # a class hold-out removes no task
    held_t = ds.held_out("t", ("003_pan", "pour"))
    objs, tsks = held_t.excluded_names(names, tasks)
    assert objs == [] and tsks == ["pour", "pour water"]
    assert not held_t.excludes_task("pouring")
