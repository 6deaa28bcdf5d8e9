"""benchmarks/bench_alignment.py: its success criterion, its crops and motions, and a --quick
run on the real scans (one mug view pair, one RealSense crop) from an empty feature cache."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from fixtures import load_script
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench():
    return load_script("benchmarks/bench_alignment.py")


def _pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _about(point: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Rotation ``R`` about ``point``."""
    return _pose(R, point - R @ point)


@pytest.fixture
def mug_like(rng):
    """A 5 cm-radius cylinder, 10 cm tall, centred 0.6 m from the origin (like a camera frame)."""
    phi = rng.uniform(0, 2 * np.pi, 3000)
    z = rng.uniform(-0.05, 0.05, 3000)
    return np.stack([0.05 * np.cos(phi), 0.05 * np.sin(phi), z], 1) + [0.1, 0.0, 0.6]


def test_identity_perturbed_estimate_is_a_success_and_90_degrees_off_a_failure(bench, mug_like):
    c = mug_like.mean(0)
    T_true = _pose(Rotation.from_euler("xyz", [20, -35, 70], degrees=True).as_matrix(), [1, 2, 3])
    small = _about(c, Rotation.from_rotvec(np.radians(2.0) * np.array([0.6, 0.8, 0])).as_matrix())
    small[:3, 3] += [0.002, 0.0, -0.001]
    near = bench.pose_errors(T_true @ small, T_true, mug_like)
    assert near["success"] and near["rot_deg"] == pytest.approx(2.0, abs=1e-6)
    assert near["trans_m"] < 0.003
    tilted = _about(c, Rotation.from_rotvec([np.pi / 2, 0, 0]).as_matrix())  # 90 deg, not the axis
    far = bench.pose_errors(T_true @ tilted, T_true, mug_like)
    assert not far["success"] and far["rot_deg"] == pytest.approx(90.0, abs=1e-6)
    assert not far["success_adds"]
    shifted = _pose(np.eye(3), [0.0, 0.015, 0.0])  # right rotation, 1.5 cm off
    assert not bench.pose_errors(T_true @ shifted, T_true, mug_like)["success"]


def test_thresholds_are_strict_inequalities_at_10_degrees_and_1_cm(bench):
    assert bench.is_success(9.99, 0.00999)
    assert not bench.is_success(10.0, 0.0)
    assert not bench.is_success(0.0, 0.01)


def test_translation_error_is_measured_at_the_memory_centroid_not_the_frame_origin(bench, mug_like):
    c = mug_like.mean(0)
    R5 = Rotation.from_rotvec([0, np.radians(5.0), 0]).as_matrix()
    about_origin = bench.pose_errors(_pose(R5, [0, 0, 0]), np.eye(4), mug_like)
    # 5 deg about a point 0.6 m away moves the object ~5 cm: a failure, though the angle is fine
    assert about_origin["rot_deg"] == pytest.approx(5.0)
    assert about_origin["trans_m"] == pytest.approx(2 * np.linalg.norm(c) * np.sin(np.radians(2.5)))
    assert not about_origin["success"]
    assert bench.pose_errors(_about(c, R5), np.eye(4), mug_like)["success"]


def test_adds_forgives_a_turn_about_the_symmetry_axis_but_rotation_error_does_not(bench, mug_like):
    c = mug_like.mean(0)
    turn = _about(c, Rotation.from_rotvec([0, 0, np.pi / 2]).as_matrix())  # the cylinder's axis
    e = bench.pose_errors(turn, np.eye(4), mug_like)
    assert e["rot_deg"] == pytest.approx(90.0) and not e["success"]
    assert e["success_adds"] and e["adds_m"] < 0.003


def test_crop_is_a_seeded_half_space_cut_with_dropout(bench, mug_like):
    a = bench.crop_mask(mug_like, np.random.default_rng(3))
    b = bench.crop_mask(mug_like, np.random.default_rng(3))
    assert np.array_equal(a, b)
    lo = bench.CROP_KEEP[0] * (1 - bench.CROP_DROPOUT)
    hi = bench.CROP_KEEP[1] * (1 - bench.CROP_DROPOUT)
    assert lo - 0.05 < a.mean() < hi + 0.05
    # the kept points lie on one side of a plane through the cloud
    kept, cut = mug_like[a], mug_like[~a]
    from sklearn.svm import LinearSVC

    sep = LinearSVC(C=1e4, max_iter=20000).fit(
        np.concatenate([kept, cut]) - mug_like.mean(0),
        np.r_[np.ones(len(kept)), np.zeros(len(cut))],
    )
    side = sep.decision_function(kept - mug_like.mean(0))
    assert (side > 0).mean() > 0.6  # dropout removes points on both sides; the cut is one plane


def test_random_motions_are_seeded_and_off_the_euler_grid(bench):
    R_base = Rotation.from_euler("z", 57, degrees=True).as_matrix()
    M1 = bench.random_motion(np.random.default_rng([2, 5]), R_base)
    M2 = bench.random_motion(np.random.default_rng([2, 5]), R_base)
    assert np.array_equal(M1, M2)
    for s in range(10):
        M = bench.random_motion(np.random.default_rng([s, 0]), R_base)
        assert bench.grid_distance_deg(M[:3, :3] @ R_base) >= bench.OFF_GRID_DEG
        assert np.all(np.abs(M[:3, 3]) <= bench.MAX_TRANSLATION_M)
    assert bench.grid_distance_deg(np.eye(3)) == pytest.approx(0.0, abs=1e-4)


@pytest.mark.slow
def test_quick_run_on_real_scans_counts_successes_by_the_criterion_and_reuses_its_cache(
    bench, shared_data, tmp_path, capsys, monkeypatch
):
    monkeypatch.setattr(bench, "SHARED", shared_data)
    cache = tmp_path / "cache"
    assert bench.main(["--quick", "--json", "--cache-dir", str(cache)]) == 0
    first = json.loads(capsys.readouterr().out)
    recs = first["records"]
    # one mug view pair x 4 methods; one crop: grim twice (own / shared features), 3 others x 2
    assert len(recs) == 4 + 2 + 3 * 2
    assert {r["method"] for r in recs} == set(bench.METHODS)
    assert {r["group"] for r in recs} == {bench.G_VIEW_VIEW, bench.G_CROP_OWN, bench.G_CROP_SHARED}
    for r in recs:
        assert r["success"] == bench.is_success(r["rot_deg"], r["trans_cm"] / 100)
        assert r["time_ms"] == pytest.approx(r["method_ms"] + r["refine_ms"], abs=0.02)
    for m in bench.METHODS:
        overall = first["summary"][m]["overall"]
        mine = [r for r in recs if r["method"] == m and r["group"] in bench.OVERALL_GROUPS]
        assert overall["n"] == len(mine) == 2
        assert overall["success"] == sum(r["success"] for r in mine)
    # GRIM's semantic alignment solves both quick pairs (measured: ~1-2 deg, < 3 mm)
    assert all(r["success"] for r in recs if r["method"] == "grim")
    assert first["feature_cache"]["computed"] >= 3 and any(cache.glob("*.npz"))

    # the same run again: every feature set from the cache, the same answer from GRIM (open3d's
    # RANSAC is multi-threaded and not reproducible even with its seed set, so it is not compared)
    assert bench.main(["--quick", "--json", "--cache-dir", str(cache)]) == 0
    second = json.loads(capsys.readouterr().out)
    assert second["feature_cache"]["computed"] == 0
    assert second["feature_cache"]["hits"] == first["feature_cache"]["computed"]
    key = ("group", "pair", "method", "success", "rot_deg", "trans_cm", "adds_mm")

    def grim_rows(rs: list[dict]) -> list[list]:
        return [[r[k] for k in key] for r in rs if r["method"].startswith("grim")]

    assert grim_rows(second["records"]) == grim_rows(recs)

    # the Markdown table has every method and the overall column
    assert bench.main(["--quick", "--cache-dir", str(cache)]) == 0
    table = capsys.readouterr().out
    assert "| method |" in table and "overall" in table
    assert all(f"| {m} |" in table for m in bench.METHODS)


def test_no_shared_data_is_a_clear_exit_not_a_traceback(bench, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(bench, "SHARED", tmp_path / "absent")
    assert bench.main(["--quick"]) == 2
    assert "absent" in capsys.readouterr().err
