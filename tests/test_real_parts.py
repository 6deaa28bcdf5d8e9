"""benchmarks/real_parts.py: geometric part labels of mugs, pans and spatulas.

Synthetic objects built with trimesh (parts known: the mesh each point was sampled from),
seen from one side, with 1.5 mm noise, in a random orientation, are labelled almost exactly;
the real single views of ``../shared/data`` get parts of a plausible size and place; and the
part a hand-made grasp holds is what lies between its pads.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import open3d as o3d
import pytest
import trimesh
from fixtures import load_script
from scipy.spatial.transform import Rotation

from grim.errors import InputError
from grim.types import Grasp

rp = load_script("benchmarks/real_parts.py")


# ---- synthetic objects with known parts ------------------------------------------------------


def _at(mesh: trimesh.Trimesh, xyz: list[float]) -> trimesh.Trimesh:
    mesh.apply_translation(xyz)
    return mesh


def _mug_handle() -> trimesh.Trimesh:
    """A torus in the xz plane beside the wall; the half inside the wall is dropped later."""
    torus = trimesh.creation.torus(0.03, 0.006)
    torus.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    return _at(torus, [0.04, 0.0, 0.055])


def synthetic(kind: str) -> dict[str, list[trimesh.Trimesh]]:
    """The meshes of each part, object frame (+z up for the mug and the pan)."""
    if kind == "mug":  # 4 cm radius, 10 cm tall, open top, a loop handle
        wall = _at(trimesh.creation.annulus(0.037, 0.04, 0.1), [0.0, 0.0, 0.05])
        base = _at(trimesh.creation.cylinder(0.04, 0.004), [0.0, 0.0, 0.002])
        return {"body": [wall, base], "handle": [_mug_handle()]}
    if kind == "pan":  # 10 cm radius, 4 cm deep, a 16 cm flat handle
        wall = _at(trimesh.creation.annulus(0.097, 0.1, 0.04), [0.0, 0.0, 0.02])
        base = _at(trimesh.creation.cylinder(0.1, 0.004), [0.0, 0.0, 0.002])
        handle = _at(trimesh.creation.box([0.16, 0.025, 0.012]), [0.18, 0.0, 0.034])
        return {"body": [wall, base], "handle": [handle]}
    blade = _at(trimesh.creation.box([0.09, 0.065, 0.003]), [0.045, 0.0, 0.0])
    handle = _at(trimesh.creation.box([0.2, 0.02, 0.012]), [-0.1, 0.0, 0.0])
    return {"blade": [blade], "handle": [handle]}


def single_view(kind: str, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points of ``synthetic(kind)`` seen from one camera (hidden-point removal), 1.5 mm
    noise, randomly rotated: points, the true part of each, and the object's up direction."""
    rng = np.random.default_rng(seed)
    points, names = [], []
    for name, meshes in synthetic(kind).items():
        for mesh in meshes:
            p, _ = trimesh.sample.sample_surface(mesh, int(mesh.area * 6e5), seed=seed)
            if kind == "mug" and name == "handle":
                p = p[p[:, 0] > 0.041]  # the torus' half inside the wall
            points.append(p)
            names += [name] * len(p)
    R = Rotation.random(random_state=seed).as_matrix()
    pts = np.concatenate(points) @ R.T
    camera = pts.mean(axis=0) + R @ np.array([0.35, -0.2, 0.3])
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    _, visible = cloud.hidden_point_removal(camera, 100.0)
    seen = np.asarray(visible)
    noisy = pts[seen] + rng.normal(scale=0.0015, size=(len(seen), 3))
    return noisy, np.asarray(names)[seen], R[:, 2]


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("kind", ["mug", "pan", "spatula"])
def test_a_synthetic_object_with_known_parts_is_labelled_with_90_percent_accuracy(
    kind: str, seed: int
) -> None:
    points, truth, _ = single_view(kind, seed)
    parts = rp.LABELLERS[kind](points)
    got = parts.name_of(np.arange(len(points))).astype(str)
    got = np.where(got == "rim", "body", got)  # the rim is the body's top band
    assert (got == truth).mean() >= 0.9
    for name in set(truth):  # each part found, not just the biggest
        assert (got[truth == name] == name).mean() >= 0.8, name


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_mug_rim_is_the_band_at_the_open_top_whatever_the_orientation(seed: int) -> None:
    points, _, up = single_view("mug", seed)
    parts = rp.label_mug(points)
    assert parts.fit.up_checked
    assert parts.fit.axis @ up > 0.95
    height = (points - points.mean(axis=0)) @ up
    rim = height[parts.mask("rim")]
    assert rim.min() > np.percentile(height, 70)


def test_the_mug_cylinder_has_the_meshes_radius() -> None:
    points, _, _ = single_view("mug", 3)
    fit = rp.label_mug(points).fit
    assert 0.036 <= fit.radius <= 0.041
    assert 0.09 <= fit.top - fit.bottom <= 0.105


def test_a_pan_is_fitted_by_its_body_circle_and_a_spatula_blade_is_its_wide_end() -> None:
    points, _, up = single_view("pan", 4)
    disc = rp.label_pan(points).fit
    assert abs(disc.normal @ up) > 0.95
    assert 0.095 <= disc.radius <= 0.106
    points, truth, _ = single_view("spatula", 4)
    stick = rp.label_spatula(points).fit
    along = (points - stick.origin) @ stick.axis
    assert np.median(along[truth == "blade"]) > np.median(along[truth == "handle"])


def test_bad_clouds_get_one_clear_error() -> None:
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        rp.label_mug(np.zeros((10, 3)))
    bad = np.random.default_rng(0).normal(size=(200, 3))
    bad[3, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        rp.label_pan(bad)
    blob = np.random.default_rng(0).uniform(-0.01, 0.01, size=(500, 3))  # 3.5 cm across
    with pytest.raises(InputError, match="no spatula"):
        rp.label_spatula(blob)


# ---- the part a grasp holds ------------------------------------------------------------------


def _grasp(centre: list[float], width: float = 0.04) -> Grasp:
    """Approach straight down (-z), closing along x, centred at ``centre``."""
    approach, closing = np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0])
    pose = np.eye(4)
    pose[:3, :3] = np.c_[approach, closing, np.cross(approach, closing)]
    pose[:3, 3] = centre
    return Grasp(pose, width)


def _two_bars() -> tuple[np.ndarray, Any]:
    """Two bars of points along y, 1 mm apart: "handle" at x = 0, "blade" at x = 5 cm."""
    y = np.linspace(-0.0505, 0.0495, 101)
    bar = np.c_[np.zeros_like(y), y, np.zeros_like(y)]
    points = np.concatenate([bar, bar + [0.05, 0.0, 0.0]])
    blade, handle = rp.SPATULA_PARTS.index("blade"), rp.SPATULA_PARTS.index("handle")
    labels = np.r_[np.full(len(y), handle), np.full(len(y), blade)]
    stick = rp.Stick(
        np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), 0.025, np.zeros((0, 2))
    )
    return points, rp.PartLabels("spatula", rp.SPATULA_PARTS, labels, stick)


def test_a_grasp_holds_the_part_between_its_pads() -> None:
    points, parts = _two_bars()
    assert rp.grasp_part(_grasp([0.0, 0.0, 0.0]), points, parts) == "handle"
    assert rp.grasp_part(_grasp([0.05, 0.0, 0.0]), points, parts) == "blade"
    inside = rp.between_pads(points, _grasp([0.0, 0.0, 0.0]))
    # the pads are 2 cm broad (along y here) and close 4 cm apart (along x): 20 handle points
    assert inside.sum() == 20 and np.flatnonzero(inside).max() < 101


def test_a_grasp_with_nothing_between_its_pads_holds_the_part_nearest_its_centre() -> None:
    points, parts = _two_bars()
    above = _grasp([0.04, 0.0, 0.05])
    assert not rp.between_pads(points, above).any()
    assert rp.grasp_part(above, points, parts) == "blade"
    assert rp.grasp_part(_grasp([0.01, 0.0, 0.05]), points, parts) == "handle"


def test_a_wide_grasp_over_both_parts_takes_the_majority() -> None:
    points, parts = _two_bars()
    wide = _grasp([0.025, 0.0, 0.0], width=0.06)  # both bars between the pads
    inside = np.flatnonzero(rp.between_pads(points, wide))
    assert len(inside) == 40
    for majority in ("blade", "handle"):
        other = "handle" if majority == "blade" else "blade"
        labels = parts.labels.copy()
        on_other = inside[labels[inside] == rp.SPATULA_PARTS.index(other)]
        labels[on_other[:15]] = rp.SPATULA_PARTS.index(majority)  # 35 against 5
        relabelled = rp.PartLabels("spatula", rp.SPATULA_PARTS, labels, parts.fit)
        assert rp.grasp_part(wide, points, relabelled) == majority


def test_labels_and_points_must_match() -> None:
    points, parts = _two_bars()
    with pytest.raises(InputError, match="labels"):
        rp.grasp_part(_grasp([0.0, 0.0, 0.0]), points[:10], parts)


# ---- real single views -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def real(shared_data: object) -> dict[str, tuple[np.ndarray, Any]]:
    """Every real mug, pan and spatula view (10,000 points, as the benchmark uses them) and
    its labels."""
    rv = load_script("benchmarks/real_views.py")
    out = {}
    for view in rv.single_views(graspnet=False):
        if view.group not in rp.LABELLERS:
            continue
        points = np.asarray(view.cloud.points, dtype=np.float64)
        if len(points) > 10_000:
            keep = np.random.default_rng(0).choice(len(points), 10_000, replace=False)
            points = points[np.sort(keep)]
        out[view.name] = (points, rp.LABELLERS[view.group](points))
    return out


def _views(real: dict, category: str) -> list[tuple[str, np.ndarray, Any]]:
    found = [(n, p, lab) for n, (p, lab) in real.items() if lab.category == category]
    assert found, f"no real {category} view"
    return found


def test_every_real_mug_has_a_handle_on_one_side_of_its_cylinder(real: dict) -> None:
    for name, points, parts in _views(real, "mug"):
        fit = parts.fit
        assert 0.03 <= fit.radius <= 0.05, name
        assert 0.03 <= parts.fraction("handle") <= 0.25, name
        assert parts.fraction("body") + parts.fraction("rim") >= 0.6, name
        rel = points[parts.mask("handle")] - fit.centre
        radial = rel - np.outer(rel @ fit.axis, fit.axis)
        mean_dir = radial.mean(axis=0) / np.linalg.norm(radial.mean(axis=0))
        cos = radial @ mean_dir / np.linalg.norm(radial, axis=1)
        assert (cos > np.cos(np.radians(60))).mean() >= 0.95, name  # one side, not a ring
        assert fit.up_checked, name


def test_every_real_pan_has_its_handle_outside_the_body_circle(real: dict) -> None:
    for name, points, parts in _views(real, "pan"):
        fit = parts.fit
        assert 0.04 <= fit.radius <= 0.1, name
        assert 0.03 <= parts.fraction("handle") <= 0.4, name
        assert parts.fraction("body") >= 0.5, name
        rel = fit.in_plane(points)
        handle = rel[parts.mask("handle")]
        assert np.linalg.norm(handle, axis=1).min() > fit.radius, name
        reach = handle @ fit.handle_direction
        assert reach.max() - fit.radius >= 0.05, name  # a handle, not a bulge of the rim
        body = rel[parts.mask("body")]
        assert np.percentile(np.linalg.norm(body, axis=1), 99) <= 1.2 * fit.radius, name


def test_every_real_spatula_has_its_blade_at_the_wide_end(real: dict) -> None:
    for name, points, parts in _views(real, "spatula"):
        fit = parts.fit
        assert 0.1 <= parts.fraction("blade") <= 0.6, name
        along = (points - fit.origin) @ fit.axis
        across = (points - fit.origin) @ fit.width_axis
        blade, handle = parts.mask("blade"), parts.mask("handle")
        assert along[blade].min() >= along[handle].max() - 1e-9, name  # one end
        assert np.ptp(along[handle]) >= 0.05 and np.ptp(along[blade]) >= 0.03, name
        assert _spread(across[blade]) >= 1.5 * _spread(across[handle]), name


def _spread(values: np.ndarray) -> float:
    lo, hi = np.percentile(values, [5, 95])
    return float(hi - lo)


# ---- the benchmark's tally -------------------------------------------------------------------


def _record(group: str, method: str, gs_ok: bool, ok: bool) -> dict:
    return {"group": group, "method": method, "gs_ok": gs_ok, "ok": ok}


def test_the_benchmark_counts_right_grasps_per_group_and_checks_its_targets() -> None:
    br = load_script("benchmarks/bench_real.py")
    records = [_record("mug", "default", True, True) for _ in range(9)]
    records += [_record("pan", "default", True, False), _record("pan", "default", False, True)]
    records += [_record("mug", "worse", True, False), _record("mug", "worse", True, True)]
    counts = br.totals(records)
    assert counts["default"]["mug"] == {"n": 9, "gs": 9, "chosen": 9}
    assert counts["default"]["pan"] == {"n": 2, "gs": 1, "chosen": 1}
    assert counts["default"]["all"] == {"n": 11, "gs": 10, "chosen": 10}
    assert br.targets(counts["default"]) == (True, True)  # 10/11 >= 90 %
    assert br.targets(counts["worse"]) == (False, False)  # 1 of 2, below G_S's 2
