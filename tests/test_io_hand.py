"""grim.io.hand: reading 21 hand keypoints from .npy / .json / .txt / .csv files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from grim.errors import LoadError
from grim.hand import hand_keypoints_to_grasp
from grim.io.hand import load_hand_keypoints

KP = np.random.default_rng(0).uniform(-0.05, 0.05, size=(21, 3))


def test_npy_plain_and_batched_of_one(tmp_path: Path):
    np.save(tmp_path / "a.npy", KP)
    np.save(tmp_path / "b.npy", KP[None].astype(np.float32))
    np.testing.assert_array_equal(load_hand_keypoints(tmp_path / "a.npy"), KP)
    np.testing.assert_allclose(load_hand_keypoints(str(tmp_path / "b.npy")), KP, atol=1e-7)


def test_json_lists_dicts_and_wrapped(tmp_path: Path):
    (tmp_path / "l.json").write_text(json.dumps(KP.tolist()))
    dicts = [{"x": x, "y": y, "z": z, "visibility": 0.9} for x, y, z in KP.tolist()]
    (tmp_path / "d.json").write_text(json.dumps(dicts))
    (tmp_path / "w.json").write_text(json.dumps({"landmarks": dicts}))
    (tmp_path / "k.json").write_text(json.dumps({"keypoints": KP.tolist()}))
    for name in ("l", "d", "w", "k"):
        np.testing.assert_allclose(load_hand_keypoints(tmp_path / f"{name}.json"), KP)


def test_text_and_csv(tmp_path: Path):
    np.savetxt(tmp_path / "a.txt", KP, header="x y z")
    np.savetxt(tmp_path / "a.csv", KP, delimiter=",")
    np.testing.assert_allclose(load_hand_keypoints(tmp_path / "a.txt"), KP)
    np.testing.assert_allclose(load_hand_keypoints(tmp_path / "a.csv"), KP)


def test_a_loaded_file_feeds_the_hand_converter(tmp_path: Path):
    hand = np.zeros((21, 3))
    hand[[2, 3, 4]] = [0.1, -0.02, 0.0]  # thumb
    hand[[6, 7, 8, 10, 11, 12]] = [0.1, 0.02, 0.0]  # index and middle
    hand[[0, 1, 5, 9, 13, 17]] = [0.0, 0.0, 0.0]  # palm
    np.save(tmp_path / "hand.npy", hand)
    g = hand_keypoints_to_grasp(load_hand_keypoints(tmp_path / "hand.npy"))
    np.testing.assert_allclose(g.pose[:3, 3], [0.1, 0.0, 0.0])
    assert g.width == pytest.approx(0.04)


@pytest.mark.parametrize(
    ("name", "write", "match"),
    [
        ("a.ply", lambda p: p.write_text("ply"), "unknown hand keypoint file type"),
        ("missing.npy", None, "no such file"),
        ("short.npy", lambda p: np.save(p, KP[:20]), r"got shape \(20, 3\)"),
        ("nan.npy", lambda p: np.save(p, np.full((21, 3), np.nan)), "63 NaN values"),
        ("obj.npy", lambda p: np.save(p, np.array([{"a": 1}] * 21), allow_pickle=True), "pickle"),
        ("bad.json", lambda p: p.write_text("{not json"), "cannot read"),
        ("nokey.json", lambda p: p.write_text(json.dumps({"points": []})), "keypoints"),
        ("noz.json", lambda p: p.write_text(json.dumps([{"x": 0, "y": 0}] * 21)), "lacks 'z'"),
        ("text.json", lambda p: p.write_text(json.dumps([["a", "b", "c"]] * 21)), "3 numbers"),
        ("bad.txt", lambda p: p.write_text("1 2\n3 4\n"), "21 keypoints"),
        ("strs.npy", lambda p: np.save(p, np.array([["a"] * 3] * 21)), "dtype"),
        ("empty.csv", lambda p: p.write_text(""), "empty"),
    ],
)
def test_bad_files_raise_load_error_naming_the_file(tmp_path: Path, name, write, match):
    path = tmp_path / name
    if write is not None:
        write(path)
    with pytest.raises(LoadError, match=match) as err:
        load_hand_keypoints(path)
    assert name in str(err.value)


def test_messages_can_name_an_upload(tmp_path: Path):
    np.save(tmp_path / "x.npy", KP[:3])
    with pytest.raises(LoadError, match="^my_hand.npy: "):
        load_hand_keypoints(tmp_path / "x.npy", name="my_hand.npy")
