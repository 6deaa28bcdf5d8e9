"""grim.candidates: the sampler (contact pairs; one-face hypotheses with a viewpoint), the
scorer and jaw fit for any grasp, and external candidates."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from grim.candidates import (
    EVALUATION_FIELDS,
    GRASP_KINDS,
    HYPOTHESIS_KINDS,
    POSE_FORMATS,
    SAMPLER_FIELDS,
    SamplerConfig,
    candidates_from_graspnet_rows,
    candidates_from_poses,
    estimate_normals,
    evaluate_grasps,
    fit_grasps,
    sample_candidates,
    symmetric_rotation_angle,
)
from grim.errors import InputError
from grim.gripper import (
    DEFAULT_GRIPPER,
    GripperModel,
    acronym_to_internal,
    graspnet_rows_join,
    internal_to_acronym,
)
from grim.types import FeatureCloud, GraspSet

ROOT = Path(__file__).resolve().parents[1]


# ---- an independent oracle: one grasp at a time, straight from GripperModel ------------------


def gripper_frame(points: np.ndarray, grasps: GraspSet, k: int) -> np.ndarray:
    return (points - grasps.translations[k]) @ grasps.rotations[k]


def penetration(points: np.ndarray, grasps: GraspSet, gripper: GripperModel) -> np.ndarray:
    """Per grasp: how deep the deepest point lies inside a finger or palm box (0 = free)."""
    out = np.zeros(len(grasps))
    for k in range(len(grasps)):
        q = gripper_frame(points, grasps, k)
        for centre, half in gripper.boxes(grasps.widths[k]):
            depth = half - np.abs(q - centre)
            inside = (depth > 0).all(axis=1)
            if inside.any():
                out[k] = max(out[k], float(depth[inside].min(axis=1).max()))
    return out


def points_between(points: np.ndarray, grasps: GraspSet, gripper: GripperModel) -> np.ndarray:
    out = np.zeros(len(grasps), dtype=int)
    for k in range(len(grasps)):
        centre, half = gripper.closing_region(grasps.widths[k])
        q = gripper_frame(points, grasps, k)
        out[k] = int(((np.abs(q - centre) <= half).all(axis=1)).sum())
    return out


# ---- tiny known shapes ------------------------------------------------------------------------


def box_cloud(
    size: tuple[float, float, float], n: int, seed: int, *, normals: bool = True
) -> FeatureCloud:
    """Points uniformly on the surface of an axis-aligned box (off the origin on purpose),
    with their exact outward face normals unless ``normals=False``."""
    rng = np.random.default_rng(seed)
    half = np.asarray(size) / 2
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
    face_axis = rng.choice(3, size=n, p=areas / areas.sum())
    pts = rng.uniform(-half, half, size=(n, 3))
    sign = rng.choice([-1.0, 1.0], size=n)
    pts[np.arange(n), face_axis] = sign * half[face_axis]
    nrm = np.zeros((n, 3))
    nrm[np.arange(n), face_axis] = sign
    return FeatureCloud(points=pts + [0.3, -0.1, 0.5], normals=nrm if normals else None)


def cylinder_cloud(radius: float, height: float, n: int, seed: int) -> FeatureCloud:
    """A closed cylinder along z (side and caps) with exact outward normals."""
    rng = np.random.default_rng(seed)
    side_area, cap_area = 2 * math.pi * radius * height, math.pi * radius**2
    n_side = int(n * side_area / (side_area + 2 * cap_area))
    phi = rng.uniform(0, 2 * math.pi, n_side)
    side = np.c_[radius * np.cos(phi), radius * np.sin(phi), rng.uniform(0, height, n_side)]
    side_n = np.c_[np.cos(phi), np.sin(phi), np.zeros(n_side)]
    n_cap = n - n_side
    r = radius * np.sqrt(rng.uniform(0, 1, n_cap))
    phi = rng.uniform(0, 2 * math.pi, n_cap)
    top = rng.integers(0, 2, n_cap)
    cap = np.c_[r * np.cos(phi), r * np.sin(phi), height * top]
    cap_n = np.c_[np.zeros((n_cap, 2)), 2.0 * top - 1.0]
    return FeatureCloud(points=np.r_[side, cap], normals=np.r_[side_n, cap_n])


@pytest.fixture(scope="module")
def box() -> FeatureCloud:
    return box_cloud((0.04, 0.05, 0.10), 3000, seed=1)


@pytest.fixture(scope="module")
def box_grasps(box: FeatureCloud) -> GraspSet:
    return sample_candidates(box, n_candidates=200, seed=0)


@pytest.fixture(scope="module")
def cylinder() -> FeatureCloud:
    return cylinder_cloud(0.02, 0.08, 3000, seed=2)


@pytest.fixture(scope="module")
def cylinder_grasps(cylinder: FeatureCloud) -> GraspSet:
    return sample_candidates(cylinder, n_candidates=200, seed=0)


def test_box_grasps_are_collision_free_and_hold_the_box(box, box_grasps):
    assert len(box_grasps) == 200
    pts = box.points.astype(np.float64)
    # the sampler checks a 2.5 mm voxel copy of the cloud (here: nearly all of it)
    assert penetration(pts, box_grasps, DEFAULT_GRIPPER).max() < 0.001
    assert points_between(pts, box_grasps, DEFAULT_GRIPPER).min() >= 5
    assert np.all(box_grasps.widths <= DEFAULT_GRIPPER.max_width + 1e-12)


def test_box_grasps_close_across_opposite_faces(box, box_grasps):
    # the closing axis is within the friction cone of a face normal: x (4 cm) or y (5 cm);
    # z is 10 cm, wider than the gripper opens
    closing = np.abs(box_grasps.closing)
    cos_cone = math.cos(math.radians(SamplerConfig().max_normal_angle_deg))
    assert np.all(np.maximum(closing[:, 0], closing[:, 1]) >= cos_cone)
    assert np.all(closing[:, 2] < cos_cone)
    lo, hi = box.points.min(axis=0), box.points.max(axis=0)
    assert np.all((box_grasps.translations >= lo - 1e-6) & (box_grasps.translations <= hi + 1e-6))
    along_x = closing[:, 0] >= cos_cone
    cd = box_grasps.fields["contact_distance"]
    assert np.all(cd[along_x] >= 0.04 - 1e-6) and np.all(cd[~along_x] >= 0.05 - 1e-6)


def test_cylinder_grasps_pinch_through_the_axis(cylinder, cylinder_grasps):
    assert len(cylinder_grasps) > 50
    pts = cylinder.points.astype(np.float64)
    assert penetration(pts, cylinder_grasps, DEFAULT_GRIPPER).max() < 0.001
    # side grasps close horizontally through (near) the axis; a chord at an angle theta from
    # the radius leaves the axis by r*sin(theta) <= r*sin(cone)
    side = np.abs(cylinder_grasps.closing[:, 2]) < 0.5
    assert side.sum() > 20
    t, y = cylinder_grasps.translations[side], cylinder_grasps.closing[side]
    y_xy = y[:, :2] / np.linalg.norm(y[:, :2], axis=1, keepdims=True)
    offset = np.abs(t[:, 0] * y_xy[:, 1] - t[:, 1] * y_xy[:, 0])  # closing line to the axis
    assert np.all(offset <= 0.02 * math.sin(math.radians(25)) + 0.002)


def test_fields_are_documented_in_range_and_sorted(box_grasps):
    assert set(box_grasps.fields) == set(SAMPLER_FIELDS)
    s = box_grasps.fields["s_geo"]
    assert np.all((s >= 0) & (s <= 1))
    assert np.all(np.diff(s) <= 0), "best first"
    for name in ("antipodal", "support", "outside"):
        v = box_grasps.fields[name]
        assert np.all((v >= 0) & (v <= 1)), name
    clr = box_grasps.fields["clearance"]
    assert np.all((clr > 0) & (clr <= SamplerConfig().clearance_cap + 1e-9))
    cfg = SamplerConfig()
    recomposed = (
        cfg.w_antipodal * box_grasps.fields["antipodal"]
        + cfg.w_support * box_grasps.fields["support"]
        + cfg.w_clearance * clr / cfg.clearance_cap
        + cfg.w_outside * box_grasps.fields["outside"]
    )
    np.testing.assert_allclose(s, recomposed, atol=1e-12)


def test_non_maximum_suppression_keeps_grasps_apart(box_grasps):
    cfg = SamplerConfig()
    d = np.linalg.norm(box_grasps.translations[:, None] - box_grasps.translations[None], axis=2)
    ang = symmetric_rotation_angle(box_grasps.rotations[:, None], box_grasps.rotations[None])
    twins = (d < cfg.nms_distance) & (ang < math.radians(cfg.nms_angle_deg))
    np.fill_diagonal(twins, False)
    assert not twins.any()


def test_same_seed_gives_the_same_grasps_and_another_seed_others(box, box_grasps):
    again = sample_candidates(box, n_candidates=200, seed=0)
    np.testing.assert_array_equal(again.rotations, box_grasps.rotations)
    np.testing.assert_array_equal(again.translations, box_grasps.translations)
    np.testing.assert_array_equal(again.fields["s_geo"], box_grasps.fields["s_geo"])
    other = sample_candidates(box, n_candidates=200, seed=1)
    assert not np.array_equal(other.translations, box_grasps.translations)


def test_normal_signs_do_not_matter(box, box_grasps):
    # the antipodal test is sign-agnostic: flipping any normals changes nothing
    flips = np.random.default_rng(0).choice([-1.0, 1.0], size=(len(box), 1))
    flipped = box.with_normals(box.normals * flips)
    again = sample_candidates(flipped, n_candidates=200, seed=0)
    np.testing.assert_array_equal(again.translations, box_grasps.translations)
    np.testing.assert_array_equal(again.fields["antipodal"], box_grasps.fields["antipodal"])


def test_estimated_normals_also_give_collision_free_box_grasps():
    box = box_cloud((0.04, 0.05, 0.10), 3000, seed=1, normals=False)
    got = sample_candidates(box, n_candidates=100, seed=0)
    assert len(got) == 100
    assert penetration(box.points.astype(np.float64), got, DEFAULT_GRIPPER).max() < 0.001
    # most close across the faces (estimated normals bend at the edges, so not all)
    closing = np.abs(got.closing)
    assert np.mean(np.maximum(closing[:, 0], closing[:, 1]) > 0.95) > 0.8


def test_an_object_wider_than_the_gripper_gives_an_empty_set_with_fields():
    cube = box_cloud((0.12, 0.12, 0.12), 3000, seed=4)
    got = sample_candidates(cube, n_candidates=50)
    assert len(got) == 0
    assert set(got.fields) == set(SAMPLER_FIELDS)
    # ... and a gripper that opens wide enough grasps it
    wide = GripperModel(max_width=0.14, finger_length=0.08)
    assert len(sample_candidates(cube, gripper=wide, n_candidates=50)) > 0


def test_estimated_normals_are_unit_and_point_away_from_the_centroid():
    rng = np.random.default_rng(5)
    v = rng.normal(size=(2000, 3))
    sphere = 0.05 * v / np.linalg.norm(v, axis=1, keepdims=True) + [0.1, 0.2, 0.3]
    n = estimate_normals(sphere)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    radial = (sphere - [0.1, 0.2, 0.3]) / 0.05
    assert np.einsum("ij,ij->i", n, radial).min() > 0.95


def test_zero_requested_or_a_tiny_cloud_is_an_empty_set(box):
    assert len(sample_candidates(box, n_candidates=0)) == 0
    assert len(sample_candidates(FeatureCloud(points=np.zeros((2, 3))))) == 0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_candidates": -1}, "n_candidates"),
        ({"n_candidates": 2.5}, "n_candidates"),
        ({"seed": "x"}, "seed"),
        ({"config": {"n_rolls": 4}}, "SamplerConfig"),
        ({"gripper": "franka"}, "GripperModel"),
    ],
)
def test_bad_arguments_are_refused(box, kwargs, match):
    with pytest.raises(InputError, match=match):
        sample_candidates(box, **kwargs)


def test_not_a_cloud_is_refused():
    with pytest.raises(InputError, match="FeatureCloud"):
        sample_candidates(np.zeros((10, 3)))  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"w_antipodal": 0.9}, "sum to 1"),
        ({"n_rolls": 0}, "n_rolls"),
        ({"max_normal_angle_deg": 95.0}, "below 90"),
        ({"voxel_size": -0.01}, "voxel_size"),
        ({"depths": ()}, "depths"),
        ({"depths": (float("nan"),)}, "depths"),
        ({"collision_margin": -1.0}, "collision_margin"),
    ],
)
def test_bad_sampler_configs_are_refused(kwargs, match):
    with pytest.raises(InputError, match=match):
        SamplerConfig(**kwargs)


# ---- one-face hypotheses, the viewpoint, the scorer and the jaw fit --------------------------

CAMERA_ABOVE = np.array([0.3, -0.1, 1.0])


@pytest.fixture(scope="module")
def full_box() -> FeatureCloud:
    """A 4 x 5 x 3 cm box (centre (0.3, -0.1, 0.5)), every face."""
    return box_cloud((0.04, 0.05, 0.03), 6000, seed=7)


@pytest.fixture(scope="module")
def top_view(full_box: FeatureCloud) -> FeatureCloud:
    """What a camera 0.5 m straight above the box sees: its top face only (the sides face
    away from it, the bottom is hidden)."""
    top = full_box.points[:, 2] > 0.5 + 0.015 - 1e-6
    return FeatureCloud(points=full_box.points[top])


@pytest.fixture(scope="module")
def top_view_grasps(top_view: FeatureCloud) -> GraspSet:
    return sample_candidates(top_view, n_candidates=100, seed=0, viewpoint=CAMERA_ABOVE)


def test_without_a_viewpoint_one_seen_face_gives_no_contact_pair():
    # the top face alone has no antipodal pair: contact pairs (no camera, none estimated)
    # find nothing
    top = box_cloud((0.04, 0.05, 0.03), 6000, seed=7)
    view = FeatureCloud(points=top.points[top.points[:, 2] > 0.515 - 1e-6])
    pairs_only = SamplerConfig(estimate_viewpoint=False)
    assert len(sample_candidates(view, n_candidates=50, seed=0, config=pairs_only)) == 0


def test_with_the_viewpoint_a_box_seen_from_above_is_grasped_across_its_top(
    top_view, top_view_grasps, full_box
):
    got = top_view_grasps
    assert len(got) >= 50
    assert {GRASP_KINDS[int(k)] for k in got.fields["kind"]} <= {
        "normal_approach",
        "single_contact",
    }
    # the fingers go down the box's unseen sides and never into its unseen body: they follow
    # the camera rays (up to 3 deg off vertical at the box's edges), so a fingertip may graze
    # a side by ~1 mm (measured at most 1.4 mm), well inside the 2 mm clearance budget
    pen = penetration(full_box.points.astype(np.float64), got, DEFAULT_GRIPPER)
    assert pen.max() < 0.002 and np.median(pen) < 0.001
    # approaching from the camera's side, closing across the top: the jaws are fitted to
    # the seen width between them plus clearance (4 or 5 cm across the faces, more at a slant)
    assert np.all(got.approach[:, 2] < -0.5)
    assert np.all(np.abs(got.closing[:, 2]) < 0.5)
    margin = SamplerConfig().width_margin
    np.testing.assert_allclose(got.widths, got.fields["contact_distance"] + margin, atol=1e-4)
    closes_x = np.abs(got.closing[:, 0]) > 0.95
    closes_y = np.abs(got.closing[:, 1]) > 0.95
    assert closes_x.any() and closes_y.any()
    assert np.all(got.widths[closes_x] >= 0.04 + margin - 1e-3)
    assert np.all(got.widths[closes_y] >= 0.05 + margin - 1e-3)


def test_the_viewpoint_keeps_grippers_out_of_the_space_the_camera_did_not_see(top_view):
    # forced one-face hypotheses without the viewpoint: some fingers end up inside the box
    # (below its seen top); with it, none (previous test)
    cfg = SamplerConfig(hypotheses=("normal_approach", "single_contact"))
    blind = sample_candidates(top_view, n_candidates=100, seed=0, config=cfg)
    full = box_cloud((0.04, 0.05, 0.03), 6000, seed=7).points.astype(np.float64)
    assert np.mean(penetration(full, blind, DEFAULT_GRIPPER) > 0.001) > 0.1


def test_default_hypotheses_add_the_one_face_kinds_only_with_a_viewpoint():
    cfg = SamplerConfig()
    assert cfg.active_hypotheses(has_viewpoint=False) == ("contact_pair",)
    assert cfg.active_hypotheses(has_viewpoint=True) == HYPOTHESIS_KINDS
    only = SamplerConfig(hypotheses=("normal_approach",))
    assert only.active_hypotheses(has_viewpoint=False) == ("normal_approach",)


def test_evaluate_grasps_gives_the_samplers_own_scores_back(box, box_grasps, top_view):
    got = evaluate_grasps(box, box_grasps)
    assert set(EVALUATION_FIELDS) <= set(got.fields)
    np.testing.assert_array_equal(got.fields["collision_free"], np.ones(len(box_grasps)))
    for name in ("s_geo", "antipodal", "support", "clearance", "points_between"):
        np.testing.assert_allclose(got.fields[name], box_grasps.fields[name], atol=1e-12)
    # the one-face kinds too (fitted jaws), from the same viewpoint
    own = sample_candidates(top_view, n_candidates=60, seed=3, viewpoint=CAMERA_ABOVE)
    again = evaluate_grasps(top_view, own, viewpoint=CAMERA_ABOVE)
    np.testing.assert_allclose(again.fields["s_geo"], own.fields["s_geo"], atol=1e-12)
    np.testing.assert_array_equal(again.fields["occluded"], np.zeros(len(own)))


def test_evaluate_grasps_agrees_with_an_independent_collision_oracle(box, box_grasps):
    # the sampler's grasps pushed around: some now cut into the box
    rng = np.random.default_rng(4)
    moved = GraspSet(
        box_grasps.rotations,
        box_grasps.translations + rng.normal(scale=0.006, size=box_grasps.translations.shape),
        box_grasps.widths,
    )
    got = evaluate_grasps(box, moved)
    free = got.fields["collision_free"] == 1
    pen = penetration(box.points.astype(np.float64), moved, DEFAULT_GRIPPER)
    assert 0.1 < free.mean() < 0.9
    assert pen[free].max() < 0.001  # free: nothing of the (thinned) cloud inside a box
    assert np.all(pen[~free] > 0)
    assert np.all(got.fields["s_geo"][~free] == 0)
    assert np.all(got.fields["s_geo"][free] > 0)


def test_a_grasp_wider_than_the_gripper_is_not_collision_free(box, box_grasps):
    one = box_grasps.take(np.array([0]))
    wide = GraspSet(one.rotations, one.translations, np.array([0.2]))
    assert evaluate_grasps(box, wide).fields["collision_free"][0] == 0


def test_fit_grasps_centres_a_grasp_on_what_lies_between_its_pads(box):
    # closing along x across the 4 cm face pair, approach from +z, put 1 cm off centre and
    # opened to the full 8 cm
    R = np.stack([[0, 0, -1.0], [1.0, 0, 0], [0, -1.0, 0]], axis=1)  # columns x, y, z
    centre = np.array([0.3 + 0.01, -0.1, 0.5 + 0.04])
    g = GraspSet(R[None], centre[None], np.array([0.08]))
    fitted = fit_grasps(box, g)
    assert fitted.fields["fitted"][0] == 1
    np.testing.assert_allclose(fitted.translations[0], [0.3, -0.1, 0.54], atol=0.0015)
    np.testing.assert_allclose(fitted.widths[0], 0.04 + SamplerConfig().width_margin, atol=0.0015)
    np.testing.assert_array_equal(fitted.rotations, g.rotations)
    # nothing between the pads: left as it was
    away = GraspSet(R[None], (centre + [0.0, 0.0, 0.2])[None], np.array([0.08]))
    same = fit_grasps(box, away)
    assert same.fields["fitted"][0] == 0
    np.testing.assert_array_equal(same.translations, away.translations)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"viewpoint": [0.0, 1.0]}, "viewpoint"),
        ({"viewpoint": [0.3, -0.1, 0.5]}, "centroid|behind"),
        ({"grasps": np.eye(4)}, "GraspSet"),
        ({"config": "fast"}, "SamplerConfig"),
    ],
)
def test_evaluate_grasps_refuses_bad_input(box, box_grasps, kwargs, match):
    args = {"grasps": box_grasps, **kwargs}
    with pytest.raises(InputError, match=match):
        evaluate_grasps(box, **args)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"hypotheses": ("antipodal",)}, "contact_pair, normal_approach, single_contact"),
        ({"hypotheses": "contact_pair"}, "hypotheses"),
        ({"unseen_contact_weight": 1.5}, "unseen_contact_weight"),
        ({"approach_depths": ()}, "approach_depths"),
        ({"view_cell": 0.0}, "view_cell"),
    ],
)
def test_bad_hypothesis_settings_are_refused(kwargs, match):
    with pytest.raises(InputError, match=match):
        SamplerConfig(**kwargs)


# ---- external candidates ----------------------------------------------------------------------


def random_poses(n: int, seed: int) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    poses[:, :3, 3] = rng.uniform(-0.2, 0.2, size=(n, 3))
    return poses


@pytest.mark.parametrize("fmt", ["internal", "taskgrasp", "graspnet"])
def test_internal_like_poses_pass_through(fmt):
    poses = random_poses(7, 0)
    got = candidates_from_poses(poses, fmt)
    np.testing.assert_allclose(got.poses(), poses, atol=1e-12)
    np.testing.assert_array_equal(got.widths, np.full(7, DEFAULT_GRIPPER.max_width))
    assert "s_geo" not in got.fields


def test_acronym_poses_are_converted_to_the_internal_frame():
    internal = random_poses(5, 1)
    got = candidates_from_poses(internal_to_acronym(internal), "acronym", widths=0.05)
    np.testing.assert_allclose(got.poses(), internal, atol=1e-12)
    np.testing.assert_allclose(got.poses(), acronym_to_internal(internal_to_acronym(internal)))
    np.testing.assert_array_equal(got.widths, np.full(5, 0.05))


def test_scores_become_s_geo_clipped_and_raw_score_kept():
    got = candidates_from_poses(random_poses(3, 2), scores=[-0.2, 0.5, 1.7])
    np.testing.assert_array_equal(got.fields["s_geo"], [0.0, 0.5, 1.0])
    np.testing.assert_array_equal(got.fields["score"], [-0.2, 0.5, 1.7])


def test_one_pose_and_zero_poses():
    assert len(candidates_from_poses(np.eye(4))) == 1
    assert len(candidates_from_poses(np.zeros((0, 4, 4)))) == 0


@pytest.mark.parametrize(
    ("args", "kwargs", "match"),
    [
        ((np.eye(4), "gpd"), {}, "internal, taskgrasp, graspnet, acronym"),
        ((np.zeros((2, 3, 3)),), {}, r"\(N, 4, 4\)"),
        ((np.zeros((1, 4, 4)),), {}, "last row"),
        ((random_poses(2, 0),), {"widths": [0.1, 0.1, 0.1]}, "widths"),
        ((random_poses(2, 0),), {"widths": -0.01}, "non-negative"),
        ((random_poses(2, 0),), {"scores": [1.0]}, "scores"),
    ],
)
def test_bad_external_poses_are_refused(args, kwargs, match):
    with pytest.raises(InputError, match=match):
        candidates_from_poses(*args, **kwargs)


def test_graspnet_rows_carry_score_as_s_geo_and_their_columns():
    poses = random_poses(4, 3)
    rows = graspnet_rows_join(
        poses[:, :3, :3],
        poses[:, :3, 3],
        width=[0.02, 0.04, 0.06, 0.08],
        score=[0.1, 0.9, 1.2, 0.0],
        height=[0.02] * 4,
        depth=[0.01, 0.02, 0.03, 0.04],
        object_id=[3, 3, 4, 4],
    )
    got = candidates_from_graspnet_rows(rows)
    np.testing.assert_allclose(got.poses(), poses, atol=1e-12)
    np.testing.assert_array_equal(got.widths, [0.02, 0.04, 0.06, 0.08])
    np.testing.assert_array_equal(got.fields["s_geo"], [0.1, 0.9, 1.0, 0.0])
    np.testing.assert_array_equal(got.fields["score"], [0.1, 0.9, 1.2, 0.0])
    np.testing.assert_array_equal(got.fields["depth"], [0.01, 0.02, 0.03, 0.04])
    np.testing.assert_array_equal(got.fields["object_id"], [3, 3, 4, 4])
    assert len(candidates_from_graspnet_rows(np.zeros((0, 17)))) == 0


def test_bad_graspnet_rows_are_refused():
    with pytest.raises(InputError, match="17"):
        candidates_from_graspnet_rows(np.zeros((3, 16)))
    rows = graspnet_rows_join(np.eye(3)[None], np.zeros((1, 3)), width=[0.05])
    rows[0, 4] = 2.0  # not a rotation
    with pytest.raises(InputError, match="rotation"):
        candidates_from_graspnet_rows(rows)


def test_pose_formats_are_the_documented_four():
    assert POSE_FORMATS == ("internal", "taskgrasp", "graspnet", "acronym")


# ---- real data --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fused_mug(mug_scan: Path) -> FeatureCloud:
    pc = np.load(mug_scan / "fused_pc_clean.npy")
    return FeatureCloud(points=pc[:, :3], colors=pc[:, 3:])


def test_real_mug_candidates_are_collision_free_and_straddle_points(fused_mug):
    got = sample_candidates(fused_mug, n_candidates=500, seed=0)
    # the real scan has no inner wall and a 9 cm body: few antipodal, collision-free grasps
    # exist (rim-top chords and the handle); what comes back must be real grasps
    assert len(got) >= 30
    pts = fused_mug.points.astype(np.float64)
    # against the full 52k-point scan (the sampler checks a 2.5 mm voxel copy): grazing by
    # under 1 mm at most, below the scan's own ~1-2 mm registration error
    assert penetration(pts, got, DEFAULT_GRIPPER).max() < 0.001
    assert points_between(pts, got, DEFAULT_GRIPPER).min() >= 20
    assert np.all(got.widths <= DEFAULT_GRIPPER.max_width)


def test_real_partial_view_gives_candidates(mug_scan: Path):
    pc = np.load(mug_scan / "0_pc.npy")
    view = FeatureCloud(points=pc[:, :3])
    # no viewpoint and none estimated: contact pairs only (test_candidates_viewpoint.py has the
    # default, which estimates the camera of such a view)
    got = sample_candidates(
        view, n_candidates=200, seed=0, config=SamplerConfig(estimate_viewpoint=False)
    )
    # a single view shows one side of the mug: antipodal pairs are rare, but they exist
    assert len(got) >= 1
    assert set(got.fields["kind"]) == {0.0}  # contact pairs only
    assert penetration(view.points.astype(np.float64), got, DEFAULT_GRIPPER).max() < 0.001


def _bench():
    from fixtures import load_script

    return load_script("benchmarks/bench_sampler.py")


def test_real_single_view_with_its_camera_gives_dense_candidates_clear_of_the_unseen_back(
    mug_scan: Path,
):
    """The real 018_mug view 0 with its camera (recovered by registering the view's depth
    image to its cloud): many candidates, and they stay clear of the mug's back, which only
    the fused 3-view scan shows. Measured: 200 of 200 (10 contact pairs without the camera),
    89% free of the fused scan at 3 mm (its registration to view 0 is good to ~2 mm)."""
    bench = _bench()
    camera, fitness = bench.recover_view_camera(mug_scan, 0)
    assert fitness > 0.99
    view = FeatureCloud(points=np.load(mug_scan / "0_pc.npy")[:, :3])
    got = sample_candidates(view, n_candidates=200, seed=0, viewpoint=camera)
    pairs_only = sample_candidates(
        view, n_candidates=200, seed=0, config=SamplerConfig(estimate_viewpoint=False)
    )
    assert len(got) >= 150 and len(got) >= 10 * max(len(pairs_only), 1)
    kinds = {GRASP_KINDS[int(k)] for k in got.fields["kind"]}
    assert "normal_approach" in kinds
    T = np.load(mug_scan / "0_to_fused.npy")
    fused = np.load(mug_scan / "fused_pc_clean.npy")[:, :3]
    in_fused = GraspSet(
        T[:3, :3] @ got.rotations, got.translations @ T[:3, :3].T + T[:3, 3], got.widths
    )
    pen = bench.penetration(fused, in_fused)
    assert np.mean(pen <= 0.003) >= 0.8
    # ... and against what the camera saw, every one is free
    assert penetration(view.points.astype(np.float64), got, DEFAULT_GRIPPER).max() < 0.001


def test_acronym_mug_top_candidates_match_successful_labels_far_above_random(shared_data):
    bench = _bench()
    mesh, labels = bench.load_acronym(shared_data / "acronym")
    cloud = bench.surface_cloud(mesh, 4096, seed=0, mesh_normals=False)
    ours = sample_candidates(cloud, n_candidates=500, seed=0)
    rnd = bench.random_surface_grasps(cloud, 500, seed=0)
    mine = bench.evaluate(ours, labels, (50, 200))
    base = bench.evaluate(rnd, labels, (50, 200))
    # measured: ours 0.86 / 0.76 (3 seeds), random 0.00 / ~0.02 (benchmarks/bench_sampler.py)
    assert mine["p@50"] >= 0.5 and mine["p@200"] >= 0.5
    assert base["p@50"] <= 0.1 and base["p@200"] <= 0.1
    assert mine["coverage"] > 5 * base["coverage"]


def test_a_loaded_set_gets_s_geo_from_its_score_only_when_it_has_one(tmp_path):
    from grim.candidates import candidates_from_set
    from grim.io import load_grasps

    poses = random_poses(3, 4)
    rows = graspnet_rows_join(
        poses[:, :3, :3], poses[:, :3, 3], width=[0.03] * 3, score=[0.2, 1.4, -0.1]
    )
    np.save(tmp_path / "g.npy", rows)
    loaded = load_grasps(tmp_path / "g.npy", "graspnet")
    ready = candidates_from_set(loaded)
    np.testing.assert_array_equal(ready.fields["s_geo"], [0.2, 1.0, 0.0])
    np.testing.assert_array_equal(ready.fields["score"], loaded.fields["score"])
    plain = candidates_from_poses(poses)
    assert "s_geo" not in candidates_from_set(plain).fields
    scored = candidates_from_poses(poses, scores=[0.5, 0.6, 0.7])
    assert candidates_from_set(scored) is scored
    with pytest.raises(InputError, match="GraspSet"):
        candidates_from_set(poses)  # type: ignore[arg-type]
