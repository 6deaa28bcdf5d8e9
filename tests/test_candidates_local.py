"""grim.candidates.local: grasps around the transferred grasp G_S -- the perturbation grid,
the jaw fit, collisions and score against an independent check, the seen-space rule, and bad
input; on a synthetic object and on a real single view with TaskGrasp's annotated grasps."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures.core import penetration_depths as penetration
from fixtures.core import pose, synthetic_object

from grim.candidates import (
    DEFAULT_SAMPLER_CONFIG,
    GRASP_KINDS,
    SAMPLER_FIELDS,
    LocalConfig,
    SamplerConfig,
    evaluate_grasps,
    fit_grasps,
    local_candidates,
    sample_candidates,
    symmetric_rotation_angle,
)
from grim.candidates.local import perturbations
from grim.errors import InputError
from grim.geometry import invert_homogeneous
from grim.types import FeatureCloud, Grasp

MIN_POINTS = DEFAULT_SAMPLER_CONFIG.min_points_between


def _best_sampled(cloud: FeatureCloud) -> Grasp:
    best = sample_candidates(cloud, n_candidates=20, seed=5).take(0)
    return Grasp(best.poses()[0], float(best.widths[0]))


# ---- the perturbation grid -------------------------------------------------------------------


def test_the_grid_turns_and_moves_the_grasp_by_exactly_its_offsets():
    g = Grasp(pose(np.eye(3)[[2, 0, 1]].T, [0.1, -0.2, 0.3]), 0.05)
    cfg = LocalConfig(depths=(-0.01, 0.02), closing_shifts=(0.0, 0.005), pitches_deg=(0.0, 25.0))
    R, t = perturbations(g, cfg)
    assert len(R) == cfg.n_frames == 2 * 2 * 6 * 2
    np.testing.assert_allclose(
        np.einsum("kji,kjl->kil", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    # the approach tilts by the pitch only (a roll turns about it)
    tilt = np.degrees(np.arccos(np.clip(R[:, :, 0] @ g.pose[:3, 0], -1, 1)))
    assert set(np.round(tilt, 6)) == {0.0, 25.0}
    # the centre moves by depth along the new approach plus shift along the new closing axis
    d = t - g.pose[:3, 3]
    along_x, along_y = np.einsum("ki,ki->k", d, R[:, :, 0]), np.einsum("ki,ki->k", d, R[:, :, 1])
    assert set(np.round(along_x, 9)) == {-0.01, 0.02}
    assert set(np.round(along_y, 9)) == {0.0, 0.005}
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), np.hypot(along_x, along_y), atol=1e-12)
    # the grasp itself is one of them
    assert np.any(np.all(np.isclose(R, g.pose[:3, :3], atol=1e-12), axis=(1, 2)))


# ---- on a synthetic object ------------------------------------------------------------------


def test_around_a_sampled_grasp_every_local_candidate_is_a_collision_free_scored_grasp():
    cloud = synthetic_object(seed=0)
    g_s = _best_sampled(cloud)
    found = local_candidates(cloud, g_s)
    got = found.grasps
    assert len(got) >= 5 and set(got.fields) == set(SAMPLER_FIELDS)
    assert np.all(got.fields["kind"] == GRASP_KINDS.index("local"))
    # an independent check on the whole cloud (the scorer sees a 2.5 mm voxel copy of it)
    assert penetration(cloud.points.astype(np.float64), got).max() < 0.001
    # the sampler's own scorer agrees on every field, s_geo bit for bit
    again = evaluate_grasps(cloud, got)
    assert np.all(again.fields["collision_free"] == 1)
    assert np.all(again.fields["points_between"] >= MIN_POINTS)
    for name in SAMPLER_FIELDS[:-1]:
        np.testing.assert_array_equal(again.fields[name], got.fields[name], err_msg=name)
    assert np.all(np.diff(got.fields["s_geo"]) <= 0)  # best first
    # G_S is a grasp here: it (fitted) or a better one within NMS reach of it is kept
    fitted = fit_grasps(cloud, g_s.as_set())
    near = np.linalg.norm(got.translations - fitted.translations[0], axis=1)
    angle = np.degrees(symmetric_rotation_angle(got.rotations, fitted.rotations[0]))
    assert np.any((near <= DEFAULT_SAMPLER_CONFIG.nms_distance) & (angle < 15.0))
    assert found.n_tried == LocalConfig().n_frames >= found.n_fitted >= found.n_free
    assert found.n_free >= found.n_held == found.n_seen >= len(got)  # no viewpoint: no seen test
    assert "local candidates" in found.summary() and str(len(got)) in found.summary()


def test_the_same_inputs_give_the_same_local_candidates():
    cloud = synthetic_object(seed=0)
    g_s = _best_sampled(cloud)
    a, b = local_candidates(cloud, g_s), local_candidates(cloud, g_s)
    np.testing.assert_array_equal(a.grasps.translations, b.grasps.translations)
    np.testing.assert_array_equal(a.grasps.rotations, b.grasps.rotations)


def test_with_a_viewpoint_a_grasp_in_unseen_space_is_kept_only_when_both_contacts_are_seen():
    cloud = synthetic_object(seed=0)
    camera = cloud.centroid + [0.0, 0.0, 0.5]
    g_s = _best_sampled(cloud)
    blind = local_candidates(cloud, g_s)
    seen = local_candidates(cloud, g_s, viewpoint=camera)
    assert seen.n_held == blind.n_held and seen.n_seen < seen.n_held
    f = evaluate_grasps(cloud, seen.grasps, viewpoint=camera).fields
    two_sided = (f["one_sided"] == 0) & (f["antipodal"] > 0)
    assert np.all((f["occluded"] == 0) | two_sided)
    assert np.any(f["occluded"] == 1)  # the exemption is used, not vacuous


def test_a_transferred_grasp_far_from_the_cloud_gives_none_and_says_why():
    cloud = synthetic_object(seed=0)
    far = Grasp(pose(np.eye(3), cloud.centroid + [1.0, 0.0, 0.0]))
    found = local_candidates(cloud, far)
    assert len(found.grasps) == 0 and set(found.grasps.fields) == set(SAMPLER_FIELDS)
    assert (found.n_fitted, found.n_seen) == (0, 0)
    assert "no perturbation has points between its fingers" in found.summary()


# ---- bad input -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"cloud": np.zeros((10, 3))}, "cloud: expected a FeatureCloud"),
        ({"grasp": np.eye(4)}, "grasp: expected a Grasp"),
        ({"config": SamplerConfig()}, "config: expected a LocalConfig"),
        ({"sampler_config": LocalConfig()}, "config: expected a SamplerConfig"),
        ({"viewpoint": [0.0, 1.0]}, "viewpoint"),
        ({"gripper": "franka"}, "gripper: expected a GripperModel"),
    ],
)
def test_bad_arguments_are_refused(kwargs, match):
    args = {"cloud": synthetic_object(seed=0), "grasp": Grasp(np.eye(4))} | kwargs
    with pytest.raises(InputError, match=match):
        local_candidates(args.pop("cloud"), args.pop("grasp"), **args)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"depths": ()}, "LocalConfig.depths: need a non-empty tuple"),
        ({"depths": (0.0, float("nan"))}, "LocalConfig.depths: need a non-empty tuple"),
        ({"rolls_deg": (True,)}, "LocalConfig.rolls_deg"),
        ({"pitches_deg": "0"}, "LocalConfig.pitches_deg"),
        ({"closing_shifts": (0.2,)}, "LocalConfig.closing_shifts: every value must lie within"),
        ({"pitches_deg": (95.0,)}, "LocalConfig.pitches_deg: every value must lie within"),
    ],
)
def test_bad_grids_are_refused(kwargs, match):
    with pytest.raises(InputError, match=match):
        LocalConfig(**kwargs)


# ---- on a real single view --------------------------------------------------------------------


@pytest.mark.realdata
def test_around_graspable_annotated_grasps_on_a_real_view_the_local_candidates_are_free(
    shared_data, mug_scan
):
    """TaskGrasp's annotated grasps of 018_mug, mapped into view 0 (its own frame; the camera
    recovered), stand in for G_S. Around each that is a grasp there (fitted: collision-free,
    holding points) local candidates exist, near it, all free on the full-resolution view
    cloud, in seen space or touching seen points with both pads."""
    from fixtures import load_script

    from grim.io import load_taskgrasp_scan

    view = load_script("benchmarks/real_views.py").taskgrasp_mug(0)
    tg = load_taskgrasp_scan(mug_scan)
    T_view_from_fused = invert_homogeneous(np.load(mug_scan / "0_to_fused.npy"))
    annotated = tg.grasps.transformed(T_view_from_fused @ pose(np.eye(3), tg.object_centre))
    f = evaluate_grasps(view.cloud, fit_grasps(view.cloud, annotated)).fields
    ok = (f["fitted"] == 1) & (f["collision_free"] == 1) & (f["points_between"] >= MIN_POINTS)
    assert ok.sum() >= 10  # the claim is about many grasps, not one
    pts = view.cloud.points.astype(np.float64)
    for k in np.flatnonzero(ok):
        g_s = Grasp(annotated.poses()[k], float(annotated.widths[k]))
        got = local_candidates(view.cloud, g_s, viewpoint=view.viewpoint).grasps
        assert len(got) > 0, f"grasp {tg.grasp_ids[k]}"
        nearest = np.linalg.norm(got.translations - g_s.pose[:3, 3], axis=1).min()
        assert nearest < 0.015, f"grasp {tg.grasp_ids[k]}: nearest {nearest * 1e3:.0f} mm"
        # the collision test sees a 2.5 mm voxel copy of the 34k points: a dropped point may
        # graze a finger by up to about a voxel (measured: at most 1.2 mm)
        assert penetration(pts, got).max() < 0.002, f"grasp {tg.grasp_ids[k]}"
        again = evaluate_grasps(view.cloud, got, viewpoint=view.viewpoint).fields
        np.testing.assert_array_equal(again["s_geo"], got.fields["s_geo"])
        two_sided = (again["one_sided"] == 0) & (again["antipodal"] > 0)
        assert np.all((again["occluded"] == 0) | two_sided), f"grasp {tg.grasp_ids[k]}"
