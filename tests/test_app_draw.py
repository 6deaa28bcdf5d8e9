"""The studio's pure drawing and picking helpers (grim_studio.draw)."""

from __future__ import annotations

import colorsys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from grim_studio import draw


def _camera_looking_at(target: np.ndarray, eye: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """wxyz, position of an OpenCV-convention camera at ``eye`` looking at ``target``."""
    z = target - eye
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return draw.pose_to_wxyz_position(T)


def test_pose_round_trips_through_wxyz_position(rng: np.random.Generator) -> None:
    R = Rotation.random(random_state=1).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.normal(size=3)
    wxyz, pos = draw.pose_to_wxyz_position(T)
    assert np.allclose(draw.wxyz_position_to_pose(wxyz, pos), T, atol=1e-9)


def test_batched_rotations_match_one_by_one() -> None:
    R = Rotation.random(5, random_state=2).as_matrix()
    q = draw.rotations_to_wxyz(R)
    for i in range(5):
        assert np.allclose(draw.wxyz_position_to_pose(q[i], np.zeros(3))[:3, :3], R[i], atol=1e-9)
    assert draw.rotations_to_wxyz(np.zeros((0, 3, 3))).shape == (0, 4)


def test_display_indices_cap_large_clouds_deterministically() -> None:
    assert np.array_equal(draw.display_indices(10, 100), np.arange(10))
    a = draw.display_indices(250_000, 100_000)
    b = draw.display_indices(250_000, 100_000)
    assert len(a) == 100_000 and np.array_equal(a, b)
    assert np.all(np.diff(a) > 0) and a.max() < 250_000


def test_score_colors_span_the_colormap() -> None:
    c = draw.score_colors(np.array([0.0, 0.5, 1.0]))
    assert c.dtype == np.uint8 and c.shape == (3, 3)
    assert c[0].tolist() == [59, 82, 139]  # blue low end (viridis at 0.25)
    assert c[2].tolist() == [253, 231, 37]  # viridis high end
    assert draw.score_colors(np.zeros(0)).shape == (0, 3)


def test_one_shown_score_gets_the_high_end_not_the_dark_one() -> None:
    # With one gripper shown (or all equal) the best candidate is yellow, not a dark colour.
    flat = draw.score_colors(np.array([2.0, 2.0]))
    assert np.array_equal(flat[0], flat[1])
    assert flat[0].tolist() == [253, 231, 37]
    assert draw.score_colors(np.array([0.7])).tolist() == [[253, 231, 37]]


def _hue_deg(rgb: np.ndarray) -> float:
    return 360.0 * colorsys.rgb_to_hsv(*(np.asarray(rgb, dtype=float) / 255.0))[0]


def _luminance(rgb: np.ndarray) -> float:
    c = np.asarray(rgb, dtype=float) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return float(lin @ [0.2126, 0.7152, 0.0722])


def test_score_colours_stay_clear_of_the_special_grasps_hues_and_brighten() -> None:
    # The ramp has no magenta, red or orange (G_S, chosen, memory grasp), and each higher score
    # is brighter, so the order reads without the colour bar.
    ramp = draw.score_colors(np.linspace(0.0, 1.0, 101))
    for special in (draw.TRANSFERRED_COLOR, draw.CHOSEN_COLOR, draw.MEMORY_GRASP_COLOR):
        h = _hue_deg(np.array(special))
        for rgb in ramp:
            d = abs(_hue_deg(rgb) - h) % 360.0
            assert min(d, 360.0 - d) > 20.0, (rgb.tolist(), special)
    lum = [_luminance(rgb) for rgb in ramp]
    assert all(b > a for a, b in zip(lum, lum[1:], strict=False))


def test_pick_point_returns_the_front_surface_point() -> None:
    # Two points on the same ray: the nearer one is picked; a point off the ray is not.
    pts = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [0.3, 0.0, 1.0]])
    hit = draw.pick_point(pts, (0, 0, 0), (0, 0, 1), tolerance_rad=0.01)
    assert hit == 0
    assert draw.pick_point(pts, (0, 0, 0), (0, 1, 0), tolerance_rad=0.01) is None
    # Behind the camera never counts.
    assert draw.pick_point(pts, (0, 0, 3), (0, 0, 1), tolerance_rad=0.5) is None


def test_pixel_projection_and_click_ray_agree(rng: np.random.Generator) -> None:
    # A point projected to a pixel, and the ray back through that pixel, picks the point.
    pts = rng.normal(scale=0.05, size=(50, 3))
    target_i = int(np.argmax(pts[:, 0] - pts[:, 1]))
    eye = np.array([0.4, -0.4, 0.3])
    wxyz, pos = _camera_looking_at(np.zeros(3), eye)
    fov, w, h = 1.0, 800, 600
    uv = draw.world_to_pixel(pts[target_i], wxyz, pos, fov, w, h)
    assert uv is not None and 0 <= uv[0] <= w and 0 <= uv[1] <= h
    f = (h / 2) / np.tan(fov / 2)
    d_cam = np.array([(uv[0] - w / 2) / f, (uv[1] - h / 2) / f, 1.0])
    R = draw.wxyz_position_to_pose(wxyz, pos)[:3, :3]
    d = R @ d_cam
    hit = draw.pick_point(pts, pos, d / np.linalg.norm(d), draw.pixel_tolerance_rad(fov, h, 1.0))
    assert hit == target_i
    assert draw.world_to_pixel(eye + (eye - np.zeros(3)), wxyz, pos, fov, w, h) is None


def test_default_demo_frame_approaches_along_the_normal() -> None:
    n_in = np.array([0.0, 0.6, -0.8])
    R = draw.default_demo_frame(n_in, np.array([1.0, 0.0, 0.0]))
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R[:, 0], n_in / np.linalg.norm(n_in))
    # A view vector parallel to the normal still gives a valid frame.
    R2 = draw.default_demo_frame(np.array([1.0, 0, 0]), np.array([2.0, 0, 0]))
    assert np.allclose(R2.T @ R2, np.eye(3), atol=1e-9)


@pytest.mark.parametrize("bad", ["<script>", "a&b"])
def test_html_table_escapes_cells(bad: str) -> None:
    out = draw.html_table(("h",), [(bad,)], highlight=0)
    assert bad not in out
    assert "&lt;script&gt;" in out or "a&amp;b" in out


def test_gripper_mesh_is_the_hand_in_the_gripper_frame() -> None:
    verts, faces = draw.gripper_mesh(0.04)
    assert verts.dtype == np.float32 and faces.dtype == np.uint32
    assert len(faces) < 400  # many candidates are drawn
    # The finger pads close on +-width/2 ahead of the hand; the hand body spans ~0.2 m along y
    # behind them, along -x.
    ahead = verts[verts[:, 0] > -0.03]
    assert np.abs(ahead[:, 1]).min() == pytest.approx(0.02, abs=1e-6)
    assert verts[:, 0].max() == pytest.approx(0.01, abs=1e-6)
    assert verts[:, 1].max() == pytest.approx(0.102, abs=1e-3)
    assert verts[:, 0].min() < -0.1


def test_chosen_gripper_has_a_ball_on_its_wrist() -> None:
    plain, _ = draw.gripper_mesh(0.04)
    marked, faces = draw.gripper_mesh(0.04, marker=True)
    assert len(marked) > len(plain) and faces.max() < len(marked)
    ball = marked[len(plain) :]
    centre = ball.mean(axis=0)
    assert centre[0] < plain[:, 0].min()  # behind the hand, on the approach axis
    assert np.allclose(centre[1:], 0.0, atol=1e-6)
    assert np.ptp(ball[:, 1]) == pytest.approx(2 * draw.CHOSEN_MARKER_RADIUS, rel=0.05)


def test_gripper_outline_is_the_hands_sharp_edges() -> None:
    seg = draw.gripper_outline(0.04)
    verts, _ = draw.gripper_mesh(0.04)
    assert seg.shape[1:] == (2, 3) and seg.dtype == np.float32
    assert 40 < len(seg) < 300  # the outline, not every triangle edge
    # every end is a vertex of the hand
    d = np.linalg.norm(seg.reshape(-1, 1, 3) - verts[None], axis=2).min(axis=1)
    assert d.max() < 1e-6


def test_legend_names_each_drawing_with_its_swatch() -> None:
    out = draw.legend_html(
        [
            ("ramp", (0, 0, 0), "Candidates", "blue to yellow"),
            ("outline", draw.TRANSFERRED_COLOR, "G_S", "wire <outline>"),
            ("solid", draw.CHOSEN_COLOR, "Chosen", "ball"),
        ]
    )
    assert "<outline>" not in out and "wire &lt;outline&gt;" in out
    assert 'data-legend="outline"' in out and "background:transparent" in out
    assert "rgb(230,40,30)" in out and "linear-gradient" in out


def test_grasps_tab_legend_names_every_gripper_by_colour_and_shape() -> None:
    from grim_studio.panels.grasps import grasp_legend

    out = grasp_legend()
    for name in ("Candidates:", "Chosen:", "Transferred G_S:", "Memory grasp:", "Demonstration:"):
        assert name in out
    for rgb in (draw.CHOSEN_COLOR, draw.MEMORY_GRASP_COLOR, draw.DEMO_COLOR):
        assert "rgb({},{},{})".format(*rgb) in out
    assert out.count('data-legend="outline"') == 1  # G_S, told apart by shape
    assert "ball on its wrist" in out and "wire outline" in out
