"""grim.hand: a demonstrating hand (keypoints or a part-labelled mesh) → a gripper pose."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from grim.errors import InputError
from grim.gripper import DEFAULT_GRIPPER, GripperModel, check_rotations
from grim.hand import (
    HAND_PARTS,
    INDEX_MIDDLE_KEYPOINTS,
    MANO_JOINT_PARTS,
    PALM_KEYPOINTS,
    THUMB_KEYPOINTS,
    hand_keypoints_to_grasp,
    hand_mesh_to_grasp,
)


def symmetric_pinch(gap: float = 0.04) -> np.ndarray:
    """A hand whose answer is exact: finger joints at x = 0.10, thumb at y = -gap/2, index and
    middle at y = +gap/2 (z symmetric), palm joints around x = 0, y = 0."""
    kp = np.zeros((21, 3))
    for k, z in zip(THUMB_KEYPOINTS, (-0.01, 0.0, 0.01), strict=True):
        kp[k] = [0.10, -gap / 2, z]
    for k, z in zip(INDEX_MIDDLE_KEYPOINTS, (0.02, 0.01, 0.0, 0.0, -0.01, -0.02), strict=True):
        kp[k] = [0.10, gap / 2, z]
    for k, (y, z) in zip(
        PALM_KEYPOINTS,
        ((0.0, 0.0), (-0.02, 0.0), (0.02, 0.0), (0.0, 0.01), (0.0, -0.01), (0.0, 0.0)),
        strict=True,
    ):
        kp[k] = [0.0, y, z]
    for k in (14, 15, 16, 18, 19, 20):  # ring and pinky curled anywhere: they do not count
        kp[k] = [0.05, 0.03, -0.04]
    return kp


def realistic_pinch() -> np.ndarray:
    """A right hand pinching, MediaPipe order, metres (hand-made, roughly anatomical)."""
    return np.array(
        [
            [-0.090, 0.000, 0.000],  # 0 wrist
            [-0.070, -0.020, 0.000],  # 1 thumb CMC
            [-0.045, -0.035, 0.002],  # 2 thumb MCP
            [-0.020, -0.032, 0.004],  # 3 thumb IP
            [0.000, -0.020, 0.004],  # 4 thumb tip
            [-0.030, 0.020, 0.012],  # 5 index MCP
            [-0.008, 0.030, 0.012],  # 6 index PIP
            [0.003, 0.026, 0.008],  # 7 index DIP
            [0.006, 0.018, 0.004],  # 8 index tip
            [-0.032, 0.020, -0.008],  # 9 middle MCP
            [-0.010, 0.032, -0.008],  # 10 middle PIP
            [0.002, 0.028, -0.006],  # 11 middle DIP
            [0.006, 0.020, -0.004],  # 12 middle tip
            [-0.036, 0.016, -0.026],  # 13 ring MCP
            [-0.020, 0.030, -0.028],  # 14
            [-0.012, 0.030, -0.028],  # 15
            [-0.010, 0.024, -0.026],  # 16
            [-0.042, 0.010, -0.042],  # 17 pinky MCP
            [-0.030, 0.022, -0.044],  # 18
            [-0.024, 0.024, -0.044],  # 19
            [-0.022, 0.020, -0.042],  # 20
        ]
    )


def reference_grasp(kp: np.ndarray) -> tuple[np.ndarray, float]:
    """The paper's recipe written out directly."""
    thumb = kp[[2, 3, 4]].mean(axis=0)
    fingers = kp[[6, 7, 8, 10, 11, 12]].mean(axis=0)
    palm = kp[[0, 1, 5, 9, 13, 17]].mean(axis=0)
    centre = (thumb + fingers) / 2
    y = (fingers - thumb) / np.linalg.norm(fingers - thumb)
    x = centre - palm
    x -= x.dot(y) * y
    x /= np.linalg.norm(x)
    out = np.eye(4)
    out[:3, :3] = np.c_[x, y, np.cross(x, y)]
    out[:3, 3] = centre
    return out, float(np.linalg.norm(fingers - thumb))


def test_a_symmetric_pinch_gives_the_exact_gripper():
    g = hand_keypoints_to_grasp(symmetric_pinch(0.04))
    np.testing.assert_allclose(g.pose[:3, 3], [0.10, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(g.pose[:3, 0], [1.0, 0.0, 0.0], atol=1e-12)  # approach
    np.testing.assert_allclose(g.pose[:3, 1], [0.0, 1.0, 0.0], atol=1e-12)  # thumb -> fingers
    np.testing.assert_allclose(g.pose[:3, 2], [0.0, 0.0, 1.0], atol=1e-12)
    assert g.width == pytest.approx(0.04)


def test_a_realistic_hand_follows_the_recipe():
    kp = realistic_pinch()
    g = hand_keypoints_to_grasp(kp)
    want, width = reference_grasp(kp)
    np.testing.assert_allclose(g.pose, want, atol=1e-12)
    assert g.width == pytest.approx(width)
    check_rotations(g.pose[None, :3, :3])
    assert g.pose[0, 0] > 0.8  # approach points from the wrist towards the fingertips
    assert g.pose[1, 1] > 0.9  # closing from the thumb (-y) to the fingers (+y)


def test_the_width_is_clipped_to_the_gripper():
    assert hand_keypoints_to_grasp(symmetric_pinch(0.12)).width == DEFAULT_GRIPPER.max_width
    small = GripperModel(max_width=0.03)
    assert hand_keypoints_to_grasp(symmetric_pinch(0.04), gripper=small).width == 0.03


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
        lambda q: sum(v * v for v in q) > 1e-3
    ),
    st.lists(st.floats(-0.5, 0.5, allow_nan=False), min_size=3, max_size=3),
)
def test_moving_the_hand_moves_the_grasp_the_same_way(q, t):
    R = Rotation.from_quat(q).as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    kp = realistic_pinch()
    moved = hand_keypoints_to_grasp(kp @ R.T + t)
    np.testing.assert_allclose(moved.pose, T @ hand_keypoints_to_grasp(kp).pose, atol=1e-9)


def test_thumb_on_the_index_is_degenerate():
    kp = realistic_pinch()
    kp[list(THUMB_KEYPOINTS)] = kp[list(INDEX_MIDDLE_KEYPOINTS)].mean(axis=0)
    with pytest.raises(InputError, match="closing axis is undefined"):
        hand_keypoints_to_grasp(kp)


def test_palm_on_the_closing_line_is_degenerate():
    kp = symmetric_pinch()
    kp[list(PALM_KEYPOINTS)] = [0.10, 0.005, 0.0]  # on the thumb-finger line
    with pytest.raises(InputError, match="approach direction is undefined"):
        hand_keypoints_to_grasp(kp)


@pytest.mark.parametrize(
    ("kp", "match"),
    [
        (np.full((21, 3), np.nan), "non-finite"),
        (np.zeros((20, 3)), r"\(21, 3\)"),
        (np.zeros((21, 2)), r"\(21, 3\)"),
        (realistic_pinch() * 1000, "millimetres"),
        (np.array([["a"] * 3] * 21), "numbers"),
    ],
)
def test_bad_keypoints_are_refused(kp, match):
    with pytest.raises(InputError, match=match):
        hand_keypoints_to_grasp(kp)


# ---- hand meshes ------------------------------------------------------------------------------

KEYPOINT_PARTS = {
    "thumb": (2, 3, 4),
    "index": (6, 7, 8),
    "middle": (10, 11, 12),
    "palm": (0, 1, 5, 9, 13, 17),
    "ring": (14, 15, 16),
    "pinky": (18, 19, 20),
}
MANO_ID = {"palm": 0, "index": 1, "middle": 4, "pinky": 7, "ring": 10, "thumb": 13}


def mesh_from_keypoints(kp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices at the keypoints, labelled with their part: the mesh recipe must then give
    the keypoint recipe's grasp."""
    verts, labels = [], []
    for part, idx in KEYPOINT_PARTS.items():
        verts.append(kp[list(idx)])
        labels += [part] * len(idx)
    return np.concatenate(verts), np.array(labels)


def test_a_labelled_mesh_gives_the_same_grasp_as_its_keypoints():
    kp = realistic_pinch()
    verts, labels = mesh_from_keypoints(kp)
    want = hand_keypoints_to_grasp(kp)
    got = hand_mesh_to_grasp(verts, labels)
    np.testing.assert_allclose(got.pose, want.pose, atol=1e-12)
    assert got.width == pytest.approx(want.width)


def test_integer_labels_default_to_the_mano_joints():
    kp = realistic_pinch()
    verts, labels = mesh_from_keypoints(kp)
    # spread each finger over its three MANO joints (same order as mesh_from_keypoints)
    ints = np.array(
        [
            MANO_ID[part] + (0 if part == "palm" else j)
            for part, idx in KEYPOINT_PARTS.items()
            for j in range(len(idx))
        ]
    )
    assert {MANO_JOINT_PARTS[i] for i in ints} == set(HAND_PARTS)
    got = hand_mesh_to_grasp(verts, ints)
    np.testing.assert_allclose(got.pose, hand_keypoints_to_grasp(kp).pose, atol=1e-12)


def test_a_custom_label_map_and_case_and_aliases():
    kp = realistic_pinch()
    verts, labels = mesh_from_keypoints(kp)
    names = ["palm", "thumb", "index", "middle", "ring", "little"]
    ints = np.array([names.index("little" if p == "pinky" else p) for p in labels])
    got = hand_mesh_to_grasp(verts, ints, label_map=names)
    np.testing.assert_allclose(got.pose, hand_keypoints_to_grasp(kp).pose, atol=1e-12)
    mapping = {10 * i: n for i, n in enumerate(names)}
    got2 = hand_mesh_to_grasp(verts, ints * 10, label_map=mapping)
    np.testing.assert_allclose(got2.pose, got.pose)
    shouty = np.char.upper(labels.astype(str))
    np.testing.assert_allclose(hand_mesh_to_grasp(verts, shouty).pose, got.pose)


def test_mesh_vertices_of_ring_and_pinky_do_not_move_the_grasp():
    kp = realistic_pinch()
    verts, labels = mesh_from_keypoints(kp)
    far = labels == "pinky"
    verts2 = verts.copy()
    verts2[far] += [0.0, 0.0, -0.05]
    np.testing.assert_array_equal(
        hand_mesh_to_grasp(verts, labels).pose, hand_mesh_to_grasp(verts2, labels).pose
    )


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda v, lab: (v, np.where(lab == "palm", "wrist", lab)), "unknown part names"),
        (lambda v, lab: (v, lab[:-1]), "one per vertex"),
        (lambda v, lab: (v, np.where(lab == "thumb", "ring", lab)), "no vertices labelled thumb"),
        (
            lambda v, lab: (v, np.where((lab == "index") | (lab == "middle"), "ring", lab)),
            "index or middle",
        ),
        (lambda v, lab: (v, np.full(len(lab), 2.5)), "strings or integers"),
        (lambda v, lab: (v, np.full(len(lab), 99)), "not in the label map"),
        (lambda v, lab: (np.where(np.isin(lab, ["palm"])[:, None], np.nan, v), lab), "non-finite"),
        (lambda v, lab: (v * 1000, lab), "millimetres"),
    ],
)
def test_bad_meshes_are_refused(mutate, match):
    verts, labels = mesh_from_keypoints(realistic_pinch())
    v, lab = mutate(verts, labels)
    with pytest.raises(InputError, match=match):
        hand_mesh_to_grasp(v, lab)
