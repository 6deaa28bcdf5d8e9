"""``grim-studio featurize`` and ``grim-studio memory refeaturize`` on real files and a real store."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from fixtures.features import efficientnet
from fixtures.memory import make_entry

from grim.memory import MemoryStore
from grim_studio.cli import main
from grim_studio.commands.featurize import featurize, refeaturize


@pytest.fixture(scope="module", autouse=True)
def _warm_backbone():
    efficientnet()  # load (and page in) the weights once for this module


def _sphere_cloud(path: Path, n: int = 2500) -> np.ndarray:
    rng = np.random.default_rng(0)
    v = rng.normal(size=(n, 3))
    pts = 0.06 * v / np.linalg.norm(v, axis=1, keepdims=True)
    cols = (128 + 100 * np.sin(pts / 0.03)).round()
    arr = np.concatenate([pts, cols], axis=1)
    np.save(path, arr)
    return arr


def test_featurize_a_cloud_from_rendered_views_writes_points_and_features(tmp_path):
    arr = _sphere_cloud(tmp_path / "ball.npy")
    out = tmp_path / "feats.npz"
    res = CliRunner().invoke(
        main,
        [
            "featurize",
            "--cloud",
            str(tmp_path / "ball.npy"),
            "--out",
            str(out),
            "--views",
            "4",
            "--image-size",
            "128",
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output)
    assert summary["feature_model"] == "efficientnet-lite0" and summary["views"] == 4
    assert summary["real_views"] is False
    with np.load(out, allow_pickle=False) as z:
        np.testing.assert_allclose(z["points"], arr[:, :3], atol=1e-6)
        assert z["features"].shape == (len(arr), 112) and z["features"].dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(z["features"], axis=1), 1.0, atol=1e-4)
        assert str(z["feature_model"]) == "efficientnet-lite0"
        assert z["feature_filled"].sum() == summary["filled_points"]
        assert ((z["seen_count"] > 0) | z["feature_filled"]).all()


def test_featurize_from_a_real_scan_folder_recovers_the_pose_and_sees_the_cloud(tmp_path, mug_scan):
    scan = tmp_path / "scan"
    scan.mkdir()
    for name in ("color.png", "depth.npy", "camerainfo.npy", "pc.npy", "to_fused.npy"):
        shutil.copy2(mug_scan / f"1_{name}", scan / f"1_{name}")  # one view keeps it quick
    out = tmp_path / "mug.npz"
    res = CliRunner().invoke(
        featurize,
        [
            "--cloud",
            str(mug_scan / "1_pc.npy"),
            "--views-from",
            str(scan),
            "--out",
            str(out),
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output)
    assert summary["real_views"] is True and summary["views"] == 1
    assert summary["poses"][0]["fitness"] > 0.95 and summary["poses"][0]["rmse_mm"] < 2.0
    assert summary["seen_share"] > 0.9
    with np.load(out, allow_pickle=False) as z:
        assert z["features"].shape == (summary["points"], 112)


def test_a_cloud_in_another_frame_than_the_views_is_refused(tmp_path, mug_scan):
    scan = tmp_path / "scan"
    scan.mkdir()
    for name in ("color.png", "depth.npy", "camerainfo.npy", "pc.npy", "to_fused.npy"):
        shutil.copy2(mug_scan / f"1_{name}", scan / f"1_{name}")
    moved = np.load(mug_scan / "1_pc.npy", allow_pickle=False)
    moved[:, :3] += [0.0, 0.0, 1.0]  # a metre off
    np.save(tmp_path / "moved.npy", moved)
    out = tmp_path / "x.npz"
    res = CliRunner().invoke(
        main,
        [
            "featurize",
            "--cloud",
            str(tmp_path / "moved.npy"),
            "--views-from",
            str(scan),
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 1
    assert "share one frame" in res.output or "fused frame" in res.output
    assert not out.exists()


def test_an_unknown_backbone_is_one_line_listing_the_available_ones(tmp_path):
    _sphere_cloud(tmp_path / "ball.npy", n=200)
    out = tmp_path / "x.npz"
    res = CliRunner().invoke(
        main,
        [
            "featurize",
            "--cloud",
            str(tmp_path / "ball.npy"),
            "--backbone",
            "resnet",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 1
    assert "unknown backbone 'resnet'" in res.output and "efficientnet-lite0" in res.output
    assert "Traceback" not in res.output and not out.exists()


def test_bad_cloud_files_and_outputs_are_refused_without_writing(tmp_path):
    bad = tmp_path / "nan.npy"
    np.save(bad, np.full((10, 3), np.nan))
    out = tmp_path / "x.npz"
    res = CliRunner().invoke(featurize, ["--cloud", str(bad), "--out", str(out)])
    assert res.exit_code == 1 and "nan.npy" in res.output and not out.exists()
    res = CliRunner().invoke(featurize, ["--cloud", str(tmp_path / "none.npy"), "--out", str(out)])
    assert res.exit_code == 1 and not out.exists()
    _sphere_cloud(tmp_path / "ball.npy", n=200)
    res = CliRunner().invoke(
        featurize, ["--cloud", str(tmp_path / "ball.npy"), "--out", str(tmp_path / "x.txt")]
    )
    assert res.exit_code == 1 and "must end in .npz" in res.output
    res = CliRunner().invoke(
        featurize,
        [
            "--cloud",
            str(tmp_path / "ball.npy"),
            "--views-from",
            str(tmp_path / "nowhere"),
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 1 and not out.exists()


def test_refeaturize_gives_every_entry_a_new_revision_with_the_backbone(tmp_path):
    store = MemoryStore(tmp_path / "mem")
    for seed in (1, 2):
        store.add(make_entry(seed, n_points=400))
    before = {e.id: e for e in store.entries()}
    runner = CliRunner()
    res = runner.invoke(
        main, ["memory", "refeaturize", "--memory", str(tmp_path / "mem"), "--views", "3", "--json"]
    )
    assert res.exit_code == 0, res.output
    report = json.loads(res.output)
    assert sorted(report["changed"]) == sorted(before) and report["skipped"] == []
    for entry in store.entries():
        assert entry.revision == 2 and entry.feature_model == "efficientnet-lite0"
        assert entry.cloud.feature_dim == 112
        np.testing.assert_array_equal(entry.cloud.points, before[entry.id].cloud.points)
        assert store.get(entry.id, revision=1).feature_model == "test-backbone"  # kept
        # the task embedding is untouched by a new cloud
        np.testing.assert_array_equal(entry.task_embedding, before[entry.id].task_embedding)
    assert store.verify() == []
    # a second run has nothing to do; --force redoes everything
    res = runner.invoke(refeaturize, ["--memory", str(tmp_path / "mem"), "--views", "3"])
    assert res.exit_code == 0 and "0 entries re-featurized" in res.output
    res = runner.invoke(
        refeaturize, ["--memory", str(tmp_path / "mem"), "--views", "3", "--force", "--json"]
    )
    assert len(json.loads(res.output)["changed"]) == 2


def test_refeaturize_needs_an_existing_store_and_a_known_backbone(tmp_path):
    res = CliRunner().invoke(refeaturize, ["--memory", str(tmp_path / "none")])
    assert res.exit_code == 1 and "Traceback" not in res.output
    MemoryStore(tmp_path / "mem")
    res = CliRunner().invoke(refeaturize, ["--memory", str(tmp_path / "mem"), "--backbone", "x"])
    assert res.exit_code == 1 and "unknown backbone 'x'" in res.output
