"""Picking the target object in a real browser: plane removal + clustering then a click on the
cluster, and the crop box."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from grim_studio.draw import wxyz_position_to_pose
from grim_studio.panels.base import setv
from grim_studio.panels.scene import ScenePanel

from .conftest import EXAMPLE
from .driver import wait_until

pytestmark = pytest.mark.e2e


def test_click_a_cluster_then_crop_it(studio: Any) -> None:
    [d] = studio("scene")
    s = d.session
    scene_panel = s.panel(ScenePanel)
    d.select("Example", EXAMPLE)
    d.click("Load example")
    wait_until(lambda: s.scene is not None, timeout=60, what="the example scene")
    mask_target = set(s.scene.object_index.tolist())  # the mug, from the example's mask

    d.click("Find objects (remove plane, cluster)")
    wait_until(lambda: scene_panel.labels is not None, timeout=60, what="the clusters")
    assert scene_panel.labels.max() >= 1  # the mug and the bowl at least
    d.sync()
    d.shot("clusters")

    # Click the mug's front surface: its cluster becomes the target object.
    obj = s.scene.cloud.points[sorted(mask_target)].astype(np.float64)
    centre = obj.mean(axis=0)
    eye = centre + np.array([0.0, -0.5, 0.3])
    d.set_camera(eye, centre)
    view = (centre - eye) / np.linalg.norm(centre - eye)
    along = (obj - eye) @ view
    off = np.linalg.norm((obj - eye) - along[:, None] * view, axis=1)
    near = np.flatnonzero(off < 0.01)
    target = obj[near[np.argmin(along[near])]]
    d.click("Click a cluster to pick it")
    wait_until(lambda: scene_panel.picking, what="picking mode")
    d.sync()
    d.click_world(target)
    wait_until(lambda: scene_panel.labels is None, what="a cluster to be picked")
    picked = set(s.scene.object_index.tolist())
    overlap = len(picked & mask_target) / len(mask_target)
    assert overlap > 0.9 and len(picked - mask_target) < 0.05 * len(picked), overlap
    d.sync()
    d.shot("picked")

    # A crop box around the mug's upper half keeps only the picked points inside it.
    d.page.get_by_role("checkbox", name="Crop box").check()
    wait_until(lambda: scene_panel._crop is not None, what="the crop box")
    pts = s.scene.object_cloud.points
    size = np.ptp(pts, axis=0) * np.array([1.2, 1.2, 0.5])
    setv(scene_panel.crop_size, tuple(float(v) for v in size))
    crop = scene_panel._crop
    T = wxyz_position_to_pose(crop.wxyz, crop.position)
    d.sync()
    d.shot("crop-box")
    d.click("Keep points in the box")
    wait_until(lambda: len(s.scene.object_index) < len(picked), what="the crop to apply")
    kept = s.scene.cloud.points[s.scene.object_index].astype(np.float64)
    local = (kept - T[:3, 3]) @ T[:3, :3]
    assert np.all(np.abs(local) <= size / 2 + 1e-6)
    assert set(s.scene.object_index.tolist()) <= picked
    d.sync()
    d.shot("cropped")
