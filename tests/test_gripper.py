"""grim.gripper: the converters are exact inverses, and -- measured on real data -- they are
physically right: a grasp drawn in each convention puts the fingers on the same side of the
object, ACRONYM's successful grasps hold the mug between DEFAULT_GRIPPER's fingers, and so do
TaskGrasp's annotated grasps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from grim.errors import InputError
from grim.gripper import (
    ACRONYM_BASE_TO_CENTRE,
    APPROACH_AXIS,
    CLOSING_AXIS,
    DEFAULT_GRIPPER,
    GRASPNET_ROW_LEN,
    GripperModel,
    acronym_to_internal,
    check_rotations,
    graspnet_rows_join,
    graspnet_rows_split,
    internal_to_acronym,
    internal_to_taskgrasp,
    taskgrasp_to_internal,
)

# ---- helpers ---------------------------------------------------------------------------------


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def _random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = _random_rotations(rng, n)
    T[:, :3, 3] = rng.normal(size=(n, 3)) * 0.2
    T[:, 3, 3] = 1.0
    return T


def _box_counts(
    poses: np.ndarray, points: np.ndarray, boxes: list[tuple[np.ndarray, np.ndarray]]
) -> np.ndarray:
    """``(len(boxes), N)``: how many ``points`` lie inside each box ``(centre, half)`` of each
    gripper pose (boxes in the gripper frame), one pass over the points per chunk of poses."""
    out = np.zeros((len(boxes), len(poses)), dtype=np.int64)
    pts = points.astype(np.float32)
    for s in range(0, len(poses), 64):  # chunks keep memory bounded
        P = poses[s : s + 64].astype(np.float32)
        local = np.einsum("nji,nmj->nmi", P[:, :3, :3], pts[None] - P[:, None, :3, 3])
        for b, (centre, half) in enumerate(boxes):
            inside = np.all(np.abs(local - centre.astype(np.float32)) <= half, axis=2)
            out[b, s : s + 64] = inside.sum(axis=1)
    return out


def _count_in_box(
    poses: np.ndarray, points: np.ndarray, centre: np.ndarray, half: np.ndarray
) -> np.ndarray:
    """``(N,)`` number of ``points`` inside the box ``(centre, half)`` of each gripper pose."""
    return _box_counts(poses, points, [(centre, half)])[0]


def _finger_centres_world(poses: np.ndarray, gripper: GripperModel, width: float) -> np.ndarray:
    """``(N, 2, 3)`` world centres of the two finger boxes of internal-convention poses."""
    local = np.stack([c for c, _ in gripper.boxes(width)[:2]])  # (2, 3)
    return np.einsum("nij,kj->nki", poses[:, :3, :3], local) + poses[:, None, :3, 3]


def _annotated_grasps(mug_scan: Path) -> tuple[np.ndarray, np.ndarray]:
    """The 25 annotated TaskGrasp poses (object-centred) and the object-centred mug cloud."""
    poses = np.stack([np.load(mug_scan / "grasps" / str(i) / "grasp.npy") for i in range(25)])
    xyz = np.load(mug_scan / "fused_pc_clean.npy")[:, :3]
    return poses, xyz - xyz.mean(axis=0)


@pytest.fixture(scope="module")
def acronym_mug(shared_data: Path) -> dict[str, np.ndarray]:
    """ACRONYM's mug: grasp transforms, success labels, and 3000 points on the scaled mesh."""
    h5py = pytest.importorskip("h5py")
    import trimesh

    folder = shared_data / "acronym"
    (h5,) = folder.glob("Mug_*.h5")
    with h5py.File(h5, "r") as f:
        transforms = np.asarray(f["grasps/transforms"])
        success = np.asarray(f["grasps/qualities/flex/object_in_gripper"]) == 1
        scale = float(f["object/scale"][()])
    mesh = trimesh.load(next(folder.glob("Mug_*.obj")), force="mesh")
    mesh.apply_scale(scale)
    points, _ = trimesh.sample.sample_surface(mesh, 3000, seed=0)
    return {"transforms": transforms, "success": success, "points": np.asarray(points)}


# ---- exact converters ------------------------------------------------------------------------


rotation_seeds = st.integers(min_value=0, max_value=2**32 - 1)


@settings(max_examples=40, deadline=None)
@given(seed=rotation_seeds, n=st.integers(min_value=1, max_value=16))
def test_acronym_converters_are_exact_inverses_on_random_poses(seed: int, n: int) -> None:
    poses = _random_poses(np.random.default_rng(seed), n)
    np.testing.assert_allclose(internal_to_acronym(acronym_to_internal(poses)), poses, atol=1e-12)
    np.testing.assert_allclose(acronym_to_internal(internal_to_acronym(poses)), poses, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(seed=rotation_seeds, n=st.integers(min_value=1, max_value=16))
def test_taskgrasp_and_graspnet_converters_round_trip_bit_for_bit(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    poses = _random_poses(rng, n)
    np.testing.assert_array_equal(internal_to_taskgrasp(taskgrasp_to_internal(poses)), poses)
    rows = graspnet_rows_join(
        poses[:, :3, :3],
        poses[:, :3, 3],
        rng.random(n) * 0.08,
        score=rng.random(n),
        height=rng.random(n) * 0.03,
        depth=rng.random(n) * 0.04,
        object_id=rng.integers(0, 88, n).astype(float),
    )
    parts = graspnet_rows_split(rows)
    again = graspnet_rows_join(
        parts["rotations"],
        parts["translations"],
        parts["width"],
        score=parts["score"],
        height=parts["height"],
        depth=parts["depth"],
        object_id=parts["object_id"],
    )
    np.testing.assert_array_equal(again, rows)


def test_acronym_identity_pose_is_our_frame_with_axes_permuted_and_centre_ahead() -> None:
    ours = acronym_to_internal(np.eye(4))[0]
    np.testing.assert_array_equal(ours[:3, APPROACH_AXIS], [0, 0, 1])  # approach = acronym +z
    np.testing.assert_array_equal(ours[:3, CLOSING_AXIS], [1, 0, 0])  # closing = acronym +x
    np.testing.assert_allclose(ours[:3, 3], [0, 0, ACRONYM_BASE_TO_CENTRE])
    assert np.linalg.det(ours[:3, :3]) == pytest.approx(1.0)


def test_graspnet_row_layout_is_score_width_height_depth_R_rowmajor_t_object() -> None:
    R = _random_rotations(np.random.default_rng(3), 1)[0]
    row = np.concatenate([[0.9, 0.05, 0.02, 0.03], R.reshape(9), [0.1, 0.2, 0.3], [7.0]])
    parts = graspnet_rows_split(row)
    np.testing.assert_array_equal(parts["rotations"][0], R)
    np.testing.assert_array_equal(parts["translations"][0], [0.1, 0.2, 0.3])
    assert (parts["score"][0], parts["width"][0], parts["object_id"][0]) == (0.9, 0.05, 7.0)
    assert (parts["height"][0], parts["depth"][0]) == (0.02, 0.03)


def test_graspnet_rows_of_the_wrong_length_are_refused() -> None:
    with pytest.raises(InputError, match=rf"expected shape \(N, {GRASPNET_ROW_LEN}\)"):
        graspnet_rows_split(np.zeros((2, 16)))


def test_reflections_and_non_orthogonal_matrices_are_not_rotations() -> None:
    with pytest.raises(InputError, match="not proper rotations"):
        check_rotations(np.diag([1.0, 1.0, -1.0])[None])
    with pytest.raises(InputError, match="first bad index 1"):
        check_rotations(np.stack([np.eye(3), 1.1 * np.eye(3)]))
    with pytest.raises(InputError, match="acronym poses"):
        acronym_to_internal(np.diag([1.0, -1.0, 1.0, 1.0]))


# ---- the gripper model -----------------------------------------------------------------------


def test_fingers_flank_the_closing_region_without_overlapping_it() -> None:
    g = DEFAULT_GRIPPER
    (lc, lh), (rc, rh), (pc, ph) = g.boxes(0.06)
    cc, ch = g.closing_region(0.06)
    assert lc[1] + lh[1] == pytest.approx(cc[1] - ch[1])  # left finger's inner face
    assert rc[1] - rh[1] == pytest.approx(cc[1] + ch[1])  # right finger's inner face
    assert 2 * ch[1] == pytest.approx(0.06)
    assert cc[0] + ch[0] == pytest.approx(g.finger_tip_beyond_centre)
    assert pc[0] + ph[0] == pytest.approx(cc[0] - ch[0])  # the palm starts where fingers root
    assert cc[0] - ch[0] < 0.0 < cc[0] + ch[0]  # the origin lies between the pads


def test_width_is_clipped_to_the_gripper_opening() -> None:
    _, half = DEFAULT_GRIPPER.closing_region(1.0)
    assert 2 * half[1] == pytest.approx(DEFAULT_GRIPPER.max_width)


def test_the_drawn_hand_is_closed_and_its_pads_close_on_the_opening() -> None:
    for width in (0.0, 0.03, 0.08):
        mesh = DEFAULT_GRIPPER.mesh(width)
        parts = mesh.split(only_watertight=False)
        assert len(parts) == 4 and all(p.is_watertight and p.volume > 0 for p in parts)
        assert len(mesh.faces) < 400  # a few hundred triangles: many candidates are drawn
        ahead = mesh.vertices[mesh.vertices[:, 0] > -0.03]  # the fingers, ahead of the body
        assert np.abs(ahead[:, 1]).min() == pytest.approx(width / 2, abs=1e-9)
        assert mesh.vertices[:, 0].max() == pytest.approx(DEFAULT_GRIPPER.finger_tip_beyond_centre)
    # an opening beyond the gripper's is clipped, as the collision boxes clip it
    wide = DEFAULT_GRIPPER.mesh(0.5).vertices
    assert np.abs(wide[wide[:, 0] > -0.03, 1]).min() == pytest.approx(DEFAULT_GRIPPER.max_width / 2)


def test_the_collision_boxes_are_what_the_boxes_style_draws() -> None:
    # Only the drawing changed: the collision boxes (and their drawing) are the old ones.
    (lc, lh), (rc, rh), (pc, ph) = DEFAULT_GRIPPER.boxes(0.04)
    assert np.allclose(lc, [-0.0125, -0.025, 0.0]) and np.allclose(lh, [0.0225, 0.005, 0.01])
    assert np.allclose(rc, [-0.0125, 0.025, 0.0]) and np.allclose(rh, lh)
    assert np.allclose(pc, [-0.045, 0.0, 0.0]) and np.allclose(ph, [0.01, 0.03, 0.01])
    boxes = DEFAULT_GRIPPER.mesh(0.04, style="boxes")
    assert boxes.vertices[:, 1].max() == pytest.approx(0.03)
    assert len(boxes.faces) == 4 * 12


def test_the_drawn_hand_has_the_extents_of_the_franka_collision_mesh(shared_data: Path) -> None:
    """The procedural hand against the Franka hand's collision mesh shipped with ACRONYM
    (its fingers fully open), in our frame: every extent within 1 cm."""
    import trimesh

    real = trimesh.load(shared_data / "acronym" / "franka_gripper_collision_mesh.stl")
    T_acronym_from_ours = acronym_to_internal(np.eye(4))[0]  # ours -> acronym frame
    v = real.vertices @ np.linalg.inv(T_acronym_from_ours)[:3, :3].T
    v += np.linalg.inv(T_acronym_from_ours)[:3, 3]
    ours = DEFAULT_GRIPPER.mesh(DEFAULT_GRIPPER.max_width)
    assert np.abs(ours.bounds - np.stack([v.min(axis=0), v.max(axis=0)])).max() < 0.01
    # the fingers alone: the same span along the closing axis and the same length
    real_fingers = v[v[:, 0] > -0.03]
    our_fingers = ours.vertices[ours.vertices[:, 0] > -0.03]
    assert np.abs(np.abs(real_fingers[:, 1]).max() - np.abs(our_fingers[:, 1]).max()) < 0.005
    assert np.abs(np.abs(real_fingers[:, 1]).min() - np.abs(our_fingers[:, 1]).min()) < 0.002


# ---- real data: the same grasp in every convention -------------------------------------------

# Each convention's own gripper drawing, in its own frame (finger centres, metres):
# TaskGrasp's visualize.py draws fingers from x=-0.03 to +0.03 at y=+-0.07 (approach +x);
# graspnetAPI's plot_gripper_pro_max draws fingers from x=-0.024 to x=depth at y=+-width/2;
# ACRONYM's Franka control points put the fingers at x=+-0.041, z=0.066..0.112 (approach +z).
_TASKGRASP_FINGERS = np.array([[0.0, 0.07, 0.0], [0.0, -0.07, 0.0]])
_ACRONYM_FINGERS = np.array([[0.041, 0.0, 0.089], [-0.041, 0.0, 0.089]])


def _native_fingers(poses: np.ndarray, fingers_local: np.ndarray) -> np.ndarray:
    return np.einsum("nij,kj->nki", poses[:, :3, :3], fingers_local) + poses[:, None, :3, 3]


def test_real_grasps_drawn_in_each_convention_put_the_fingers_at_the_same_points(
    mug_scan: Path,
) -> None:
    poses, _ = _annotated_grasps(mug_scan)
    internal = taskgrasp_to_internal(poses)
    via_acronym = acronym_to_internal(internal_to_acronym(internal))
    rows = graspnet_rows_join(internal[:, :3, :3], internal[:, :3, 3], np.full(25, 0.08))
    parts = graspnet_rows_split(rows)
    via_graspnet = np.zeros_like(internal)
    via_graspnet[:, :3, :3], via_graspnet[:, :3, 3] = parts["rotations"], parts["translations"]
    via_graspnet[:, 3, 3] = 1.0
    ref = _finger_centres_world(internal, DEFAULT_GRIPPER, 0.08)
    for other in (via_acronym, via_graspnet):
        np.testing.assert_allclose(
            _finger_centres_world(other, DEFAULT_GRIPPER, 0.08), ref, atol=1e-12
        )


def test_real_grasps_put_each_conventions_own_fingers_on_the_same_side_of_the_mug(
    mug_scan: Path,
) -> None:
    poses, _ = _annotated_grasps(mug_scan)
    internal = taskgrasp_to_internal(poses)
    acronym = internal_to_acronym(internal)
    tg = _native_fingers(poses, _TASKGRASP_FINGERS)
    ac = _native_fingers(acronym, _ACRONYM_FINGERS)
    # the finger pairs share their closing line: same direction, same midpoint up to the drawings'
    # finger placement along the approach (ACRONYM's finger centres sit 14 mm behind the centre)
    d_tg = (tg[:, 0] - tg[:, 1]) / np.linalg.norm(tg[:, 0] - tg[:, 1], axis=1, keepdims=True)
    d_ac = (ac[:, 0] - ac[:, 1]) / np.linalg.norm(ac[:, 0] - ac[:, 1], axis=1, keepdims=True)
    np.testing.assert_allclose(np.abs(np.sum(d_tg * d_ac, axis=1)), 1.0, atol=1e-12)
    gap = np.linalg.norm(tg.mean(axis=1) - ac.mean(axis=1), axis=1)
    assert gap.max() < 0.02, gap
    # graspnet: the row built from the grasp, drawn with graspnet's fingers (x from -0.024 to
    # depth, at y = +-width/2)
    rows = graspnet_rows_join(internal[:, :3, :3], internal[:, :3, 3], np.full(25, 0.08))
    parts = graspnet_rows_split(rows)
    gn_poses = np.zeros_like(internal)
    gn_poses[:, :3, :3], gn_poses[:, :3, 3] = parts["rotations"], parts["translations"]
    gn_poses[:, 3, 3] = 1.0
    x_mid = (parts["depth"][0] - 0.024) / 2
    half_w = parts["width"][0] / 2
    gn = _native_fingers(gn_poses, np.array([[x_mid, half_w, 0.0], [x_mid, -half_w, 0.0]]))
    d_gn = (gn[:, 0] - gn[:, 1]) / np.linalg.norm(gn[:, 0] - gn[:, 1], axis=1, keepdims=True)
    np.testing.assert_allclose(np.abs(np.sum(d_tg * d_gn, axis=1)), 1.0, atol=1e-12)
    assert np.linalg.norm(tg.mean(axis=1) - gn.mean(axis=1), axis=1).max() < 0.02
    # and the approach (palm -> tips) agrees in all three
    for P in (acronym[:, :3, 2], gn_poses[:, :3, 0]):
        np.testing.assert_allclose(np.sum(P * poses[:, :3, 0], axis=1), 1.0, atol=1e-12)


# ---- real data: physics ----------------------------------------------------------------------


def test_acronym_successful_grasps_hold_the_mug_between_our_fingers(acronym_mug) -> None:
    """ACRONYM's simulated successes, converted to internal, have mug surface inside
    DEFAULT_GRIPPER's closing region and (nearly always) none inside its fingers: the constant
    ACRONYM_BASE_TO_CENTRE and the axis map are physically right. Measured: 100 % have points
    between the fingers (median ~230 of 3000), 99.8 % are finger-collision-free."""
    ok = acronym_mug["success"]
    pts = acronym_mug["points"]
    poses = acronym_to_internal(acronym_mug["transforms"][ok])
    g = DEFAULT_GRIPPER
    counts = _box_counts(poses, pts, [g.closing_region(g.max_width), *g.boxes(g.max_width)[:2]])
    inside, in_fingers = counts[0], counts[1] + counts[2]
    assert ok.sum() > 1000
    assert np.mean(inside > 0) >= 0.99
    assert np.mean(in_fingers == 0) >= 0.97


def test_acronym_with_a_wrong_offset_or_axis_map_would_miss_the_mug(acronym_mug) -> None:
    """The physical check above can fail: dropping the base-to-centre offset leaves no mug
    between the fingers, and closing along ACRONYM's y instead of x drives fingers into it."""
    ok = acronym_mug["success"]
    pts = acronym_mug["points"]
    T = acronym_mug["transforms"][ok][:400]
    g = DEFAULT_GRIPPER
    box = g.closing_region(g.max_width)
    no_offset = acronym_to_internal(T)
    no_offset[:, :3, 3] = T[:, :3, 3]
    assert np.mean(_count_in_box(no_offset, pts, *box) > 0) < 0.05
    swapped = acronym_to_internal(T)
    swapped[:, :3, 1:3] = np.stack([-swapped[:, :3, 2], swapped[:, :3, 1]], axis=2)
    hit = _box_counts(swapped, pts, g.boxes(g.max_width)[:2]).sum(axis=0)
    assert np.mean(hit == 0) < 0.6


def test_taskgrasp_annotated_grasps_hold_the_mug_between_our_fingers(mug_scan: Path) -> None:
    """Every annotated 018_mug grasp, mapped by the identity TaskGrasp -> internal, has mug
    points inside DEFAULT_GRIPPER's closing region (measured 25/25, 11 to 2150 points, median
    ~680) and 23/25 touch nothing with fingers or palm. Sliding the grasps along the approach
    only does worse (measured over -15..+20 mm: 0.92 at 0, <= 0.84 elsewhere), so TaskGrasp's
    origin is where our grasp centre is; it sits at the object's near surface (the nearest mug
    point between the fingers lies at x = -3..+10 mm)."""
    poses, pts = _annotated_grasps(mug_scan)
    internal = taskgrasp_to_internal(poses)
    g = DEFAULT_GRIPPER
    w = g.max_width
    local = np.einsum(
        "nji,nmj->nmi",
        internal[:, :3, :3].astype(np.float32),
        (pts[None] - internal[:, None, :3, 3]).astype(np.float32),
    )
    # keep, per grasp, only the points near its gripper (every box of every slid grasp lies
    # within x in [-0.08, 0.04], |y| < 0.06, |z| < 0.02)
    near = [
        loc[(loc[:, 0] > -0.08) & (loc[:, 0] < 0.04) & (np.abs(loc[:, 1:]) < [0.06, 0.02]).all(1)]
        for loc in local
    ]

    def counts(off: float, centre: np.ndarray, half: np.ndarray) -> np.ndarray:
        # sliding a grasp by ``off`` along its approach shifts the points by -off in its x
        c = centre + [off, 0.0, 0.0]
        return np.array([np.all(np.abs(loc - c) <= half, axis=1).sum() for loc in near])

    inside = counts(0.0, *g.closing_region(w))
    assert np.all(inside >= 10), inside
    share = {}
    for off_mm in (-10, -5, 0, 5, 10, 20):
        off = off_mm / 1000
        held = counts(off, *g.closing_region(w)) >= 10
        free = sum(counts(off, c, h) for c, h in g.boxes(w)) == 0
        share[off_mm] = float(np.mean(held & free))
    assert share[0] >= 0.88, share
    assert share[0] == max(share.values()), share
    slab = (np.abs(local[..., 1]) < w / 2) & (np.abs(local[..., 2]) < 0.01)
    nearest = np.where(slab, local[..., 0], np.inf).min(axis=1)
    assert np.all(np.abs(nearest) < 0.015), nearest
