"""Lifting features onto points: projection and sampling, the depth test, rendered views,
NN fill, camera pose recovery for TaskGrasp views, and cross-view consistency on the real mug."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures.features import efficientnet, mug_views_own_frame
from scipy.spatial import cKDTree

from grim.errors import InputError, PipelineError
from grim.features.lifting import (
    LiftResult,
    _sample,
    correspondence_share,
    featurize_cloud,
    lift_features,
    recover_camera_pose,
    render_views,
    visible_in_view,
)
from grim.geometry import invert_transform, project_points, rotation_angle_deg
from grim.types import FeatureCloud, RGBDView


class AreaColourBackbone:
    """A complete ImageBackbone whose features are the image's mean colour over 4x4 cells --
    a known answer for the geometry (a lifted feature must be the colour under the point)."""

    id = "test-area-colour"
    feature_dim = 3
    stride = 4
    device = "cpu"

    def extract(self, rgb: np.ndarray) -> np.ndarray:
        return self.extract_batch([rgb])[0]

    def extract_batch(self, rgbs) -> np.ndarray:
        x = np.stack(list(rgbs)).astype(np.float32)
        b, h, w, _ = x.shape
        assert h % 4 == 0 and w % 4 == 0
        x = x.reshape(b, h // 4, 4, w // 4, 4, 3).mean(axis=(2, 4))
        return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


def _sphere(n: int, radius: float, seed: int = 0) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return radius * v / np.linalg.norm(v, axis=1, keepdims=True)


def _colour_field(points: np.ndarray) -> np.ndarray:
    """A smooth colour that varies with position (period 8 cm), uint8 RGB."""
    p = points / 0.08 * 2 * np.pi
    rgb = 128 + 100 * np.stack([np.sin(p[:, 0]), np.sin(p[:, 1] + 1), np.cos(p[:, 2])], 1)
    return np.round(rgb).astype(np.uint8)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=1, keepdims=True)


# ---- sampling and visibility -----------------------------------------------------------------


def test_sampling_reads_a_cell_at_its_centre_pixel():
    """Cell (i, j) of an (h, w) map over a (H, W) image sits at pixel ((j+.5)W/w-.5, ...)."""
    h, w, H, W = 5, 7, 40, 56
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    fmap = np.stack([jj, ii]).astype(np.float32)  # each cell holds its own (j, i)
    uv = np.stack([(jj + 0.5) * W / w - 0.5, (ii + 0.5) * H / h - 0.5], -1).reshape(-1, 2)
    got = _sample(fmap, uv, float(W), float(H))
    np.testing.assert_allclose(got, np.stack([jj, ii], -1).reshape(-1, 2), atol=1e-5)
    # halfway between two cell centres: the average
    mid = _sample(fmap, np.array([[(1.0 + 0.5) * W / w - 0.5 + W / w / 2, H / h / 2 - 0.5]]), W, H)
    np.testing.assert_allclose(mid[0], [1.5, 0.0], atol=1e-5)


def test_depth_test_hides_points_behind_the_surface():
    outer, inner = _sphere(6000, 0.1), _sphere(1000, 0.05, seed=1)
    view = render_views(outer, _colour_field(outer), n_views=1, image_size=128)[0]
    vis_outer, uv = visible_in_view(outer, view, depth_tolerance=0.005)
    vis_inner, _ = visible_in_view(inner, view, depth_tolerance=0.005)
    assert not vis_inner.any()
    # the surface facing the camera is visible (grazing points at the silhouette may not be),
    # the far side is not
    eye = view.T_world_from_camera[:3, 3]
    ray = (outer - eye) / np.linalg.norm(outer - eye, axis=1, keepdims=True)
    facing = np.sum(ray * outer, axis=1) / 0.1 < -0.2
    far = np.linalg.norm(outer - eye, axis=1) > np.linalg.norm(eye) + 0.02
    assert vis_outer[facing].mean() > 0.97 and vis_outer[far].mean() < 0.02


def test_points_off_the_image_or_behind_the_camera_are_not_visible():
    view = RGBDView(
        color=np.zeros((20, 20, 3), np.uint8),
        depth=np.full((20, 20), 1.0, np.float32),
        K=np.array([[10.0, 0, 9.5], [0, 10.0, 9.5], [0, 0, 1]]),
    )
    pts = np.array([[0, 0, 1.0], [0, 0, -1.0], [5, 0, 1.0], [0, 0, 1.2], [0, 0, 1.005]])
    vis, _ = visible_in_view(pts, view, depth_tolerance=0.01)
    np.testing.assert_array_equal(vis, [True, False, False, False, True])


# ---- rendered views --------------------------------------------------------------------------


def test_rendered_cameras_surround_the_cloud_and_look_at_its_centroid():
    pts = _sphere(4000, 0.08) + [0.3, -0.2, 0.5]
    views = render_views(pts, _colour_field(pts), n_views=6, image_size=96)
    assert len(views) == 6 and all(v.shape == (96, 96) for v in views)
    eyes = np.array([v.T_world_from_camera[:3, 3] for v in views]) - pts.mean(0)
    dirs = eyes / np.linalg.norm(eyes, axis=1, keepdims=True)
    assert np.abs(dirs.mean(0)).max() < 0.35  # spread around, not on one side
    for v in views:
        uv, z, inside = project_points(pts.mean(0)[None], v.K, v.T_world_from_camera, v.shape)
        np.testing.assert_allclose(uv[0], [47.5, 47.5], atol=1.0)
        uv_all, _, inside_all = project_points(pts, v.K, v.T_world_from_camera, v.shape)
        assert inside_all.all()  # the whole cloud fits
        assert (v.depth > 0).mean() > 0.4  # and fills much of the frame


def test_zbuffer_keeps_the_nearest_surface():
    outer, inner = _sphere(8000, 0.1), _sphere(2000, 0.05, seed=1)
    pts = np.concatenate([outer, inner])
    cols = np.concatenate([np.tile([200, 0, 0], (8000, 1)), np.tile([0, 0, 200], (2000, 1))])
    for v in render_views(pts, cols.astype(np.uint8), n_views=4, image_size=96):
        fg = v.depth > 0
        assert np.all(v.color[fg][:, 2] == 0)  # no blue (inner) pixel anywhere
        assert np.all(v.color[~fg] == 255)  # white background
        # depth is the outer sphere's near side: within [d - r, d] of the camera
        dist = np.linalg.norm(v.T_world_from_camera[:3, 3])
        assert v.depth[fg].min() > dist - 0.1 - 1e-3 and v.depth[fg].max() < dist + 1e-3


def test_a_colourless_cloud_is_shaded_by_its_normals():
    pts = _sphere(6000, 0.1)
    v = render_views(pts, None, n_views=1, image_size=96)[0]
    fg = v.depth > 0
    grey = v.color[fg].astype(int)
    assert np.all(grey[:, 0] == grey[:, 1]) and np.all(grey[:, 1] == grey[:, 2])
    # a headlight on a sphere: bright in the middle, darker towards the silhouette
    rr, cc = np.nonzero(fg)
    radius = np.hypot(rr - 47.5, cc - 47.5)
    centre, rim = grey[radius < 10, 0].mean(), grey[radius > 0.8 * radius.max(), 0].mean()
    assert centre > 230 and rim < centre - 60


# ---- lifting ---------------------------------------------------------------------------------


@pytest.mark.parametrize("crop_size", [256, None])
def test_lifted_features_are_what_the_backbone_saw_under_each_point(crop_size):
    pts = _sphere(5000, 0.1)
    cols = _colour_field(pts)
    views = render_views(pts, cols, n_views=6, image_size=160)
    res = lift_features(
        pts, views, AreaColourBackbone(), depth_tolerance=0.005, crop_size=crop_size
    )
    assert isinstance(res, LiftResult) and res.feature_model == "test-area-colour"
    assert res.features.shape == (5000, 3) and res.features.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(res.features, axis=1), 1.0, atol=1e-5)
    seen = res.seen_count > 0
    assert seen.mean() > 0.98 and res.seen_count.max() >= 2
    cos = np.sum(res.features[seen] * _unit(cols[seen].astype(float)), axis=1)
    assert np.median(cos) > 0.995 and np.mean(cos > 0.98) > 0.9


def test_points_no_view_sees_get_their_nearest_seen_neighbours_feature_and_a_flag():
    outer, inner = _sphere(6000, 0.1), _sphere(500, 0.05, seed=1)
    views = render_views(outer, _colour_field(outer), n_views=4, image_size=128)
    pts = np.concatenate([outer, inner])
    res = lift_features(pts, views, AreaColourBackbone(), depth_tolerance=0.005)
    assert res.filled[6000:].all() and (res.seen_count[6000:] == 0).all()
    np.testing.assert_array_equal(res.filled, res.seen_count == 0)
    seen = np.nonzero(~res.filled)[0]
    _, nn = cKDTree(pts[seen]).query(inner)
    np.testing.assert_allclose(res.features[6000:], res.features[seen[nn]], atol=1e-6)


def test_lifting_refuses_bad_input_and_views_that_see_nothing():
    pts = _sphere(500, 0.1)
    views = render_views(pts, _colour_field(pts), n_views=2, image_size=64)
    bb = AreaColourBackbone()
    with pytest.raises(InputError, match="at least one RGB-D view"):
        lift_features(pts, [], bb)
    with pytest.raises(InputError, match="expected an RGBDView"):
        lift_features(pts, ["view"], bb)
    with pytest.raises(InputError, match="depth_tolerance"):
        lift_features(pts, views, bb, depth_tolerance=0)
    with pytest.raises(InputError, match="crop_size"):
        lift_features(pts, views, bb, crop_size=8)
    with pytest.raises(PipelineError, match="share one frame"):
        lift_features(pts + 10.0, views, bb)


def test_featurize_cloud_with_the_real_backbone_adds_flagged_unit_features():
    pts = _sphere(3000, 0.06)
    cloud = FeatureCloud(points=pts, colors=_colour_field(pts))
    out = featurize_cloud(cloud, efficientnet(), n_virtual_views=6, image_size=128)
    assert out.feature_model == "efficientnet-lite0" and out.feature_dim == 112
    np.testing.assert_allclose(np.linalg.norm(out.features, axis=1), 1.0, atol=1e-4)
    assert out.feature_filled is not None and out.feature_filled.mean() < 0.1
    np.testing.assert_array_equal(out.colors, cloud.colors)
    # features differ across the object (they describe parts, not the object as a whole)
    assert np.linalg.svd(out.features - out.features.mean(0), compute_uv=False)[1] > 1.0


def test_correspondence_share_is_one_for_exact_features_and_low_for_random(rng):
    pts = _sphere(2000, 0.1)
    feats = np.concatenate([pts, _colour_field(pts) / 255.0], axis=1)
    share, nq = correspondence_share(pts, feats, pts, feats, max_queries=500)
    assert share == 1.0 and nq == 500
    share_r, _ = correspondence_share(
        pts, rng.normal(size=(2000, 8)), pts, rng.normal(size=(2000, 8))
    )
    assert share_r < 0.05
    with pytest.raises(InputError, match="no points within"):
        correspondence_share(pts, feats, pts + 1.0, feats)


# ---- camera pose recovery --------------------------------------------------------------------


def _real_mug_points(mug_scan) -> np.ndarray:
    return np.load(mug_scan / "fused_pc_clean.npy", allow_pickle=False)[:, :3]


def test_recover_camera_pose_finds_a_known_virtual_pose(mug_scan):
    """Render the real mug from a known camera, move its cloud to an arbitrary world frame,
    and recover the pose from the depth alone."""
    pts = _real_mug_points(mug_scan)
    view = render_views(pts, None, n_views=3, image_size=240)[1]
    vis, _ = visible_in_view(pts, view, depth_tolerance=0.004)
    from scipy.spatial.transform import Rotation

    T_world_from_scan = np.eye(4)
    T_world_from_scan[:3, :3] = Rotation.from_euler("zyx", [70, -20, 35], degrees=True).as_matrix()
    T_world_from_scan[:3, 3] = [0.4, -0.1, 0.2]
    seg = pts[vis] @ T_world_from_scan[:3, :3].T + T_world_from_scan[:3, 3]
    bare = RGBDView(color=view.color, depth=view.depth, K=view.K)
    T_est, fitness, rmse = recover_camera_pose(bare, seg)
    T_true = T_world_from_scan @ view.T_world_from_camera
    assert fitness > 0.95 and rmse < 0.002
    assert rotation_angle_deg(T_est[:3, :3], T_true[:3, :3]) < 1.0
    assert np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) < 0.003


def test_recovered_taskgrasp_poses_reproject_each_cloud_onto_its_image(mug_scan):
    for sv in mug_views_own_frame(mug_scan):
        assert sv.fitness > 0.95 and sv.rmse < 0.002, (sv.index, sv.fitness, sv.rmse)
        view, pts = sv.view, sv.cloud.points.astype(np.float64)
        uv, z, inside = project_points(pts, view.K, view.T_world_from_camera, view.shape)
        assert inside.mean() > 0.99
        r = np.round(uv[inside, 1]).astype(int)
        c = np.round(uv[inside, 0]).astype(int)
        d = view.depth[r, c]
        on_depth = (d > 0) & (np.abs(d - z[inside]) < 0.01)
        assert on_depth.mean() > 0.85, (sv.index, on_depth.mean())
        # reprojection error: each cloud point vs the pixel of its nearest depth point
        rows, cols = np.nonzero(view.depth > 0)
        from grim.geometry import backproject_pixels

        cam = backproject_pixels(rows, cols, view.depth[rows, cols].astype(float), view.K)
        p_cam = (
            pts @ invert_transform(view.T_world_from_camera)[:3, :3].T
            + invert_transform(view.T_world_from_camera)[:3, 3]
        )
        _, nn = cKDTree(cam).query(p_cam)
        err_px = np.hypot(uv[:, 0] - cols[nn], uv[:, 1] - rows[nn])
        assert np.median(err_px) < 2.0, (sv.index, np.median(err_px))


def test_pose_recovery_refuses_a_cloud_that_is_not_in_the_image(mug_scan):
    sv = mug_views_own_frame(mug_scan)[1]
    bare = RGBDView(color=sv.view.color, depth=sv.view.depth, K=sv.view.K)
    with pytest.raises(PipelineError, match="could not register"):
        recover_camera_pose(bare, _sphere(3000, 0.3), seeds=1, voxel=0.012)
    with pytest.raises(InputError, match="at least 10 points"):
        recover_camera_pose(bare, np.zeros((3, 3)))


# ---- real data: do the features find the same place on the mug from another view? --------


@pytest.mark.slow
def test_efficientnet_features_match_across_real_views_far_better_than_colour_or_chance(
    mug_scan,
):
    """Each view's cloud gets features from that view's own image only; mapped to the fused
    frame, a view-0 point that view j also saw should find, by feature alone, a view-j point
    within 1 cm of itself. Measured (benchmarks/bench_features.py, 3000 queries per pair):
    efficientnet-lite0 0.50 (0->1) / 0.07 (0->2); raw RGB 0.04 / 0.03; random 0.02 / 0.02."""
    scan = mug_views_own_frame(mug_scan)
    bb = efficientnet()
    fused, eff, rgb = [], [], []
    for sv in scan:
        pts = sv.cloud.points.astype(np.float64)
        eff.append(lift_features(pts, [sv.view], bb).features)
        rgb.append(sv.cloud.colors.astype(np.float32))
        T = np.asarray(sv.T_fused_from_view)
        fused.append(pts @ T[:3, :3].T + T[:3, 3])
    rng = np.random.default_rng(0)
    rand = [rng.normal(size=(len(p), 112)) for p in fused]
    effs, bases = [], []
    for j in (1, 2):
        s_eff, nq = correspondence_share(fused[0], eff[0], fused[j], eff[j])
        s_rgb, _ = correspondence_share(fused[0], rgb[0], fused[j], rgb[j])
        s_rnd, _ = correspondence_share(fused[0], rand[0], fused[j], rand[j])
        assert nq >= 1000
        best = max(s_rgb, s_rnd)
        # 0->2 is the hard pair (a large change of viewpoint on a plain red mug)
        assert s_eff > 1.8 * best and s_eff > best + 0.03, (j, s_eff, s_rgb, s_rnd)
        effs.append(s_eff)
        bases.append(best)
    assert np.mean(effs) > 4.0 * np.mean(bases), (effs, bases)
