"""``grim-studio predict``: the JSON it writes, grasp conventions, candidates files, errors."""

from __future__ import annotations

import json
from pathlib import Path

import click
import numpy as np
import pytest
from click.testing import CliRunner
from fixtures.core import grasp_error, pose, synthetic_object
from fixtures.features import minilm
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from grim.gripper import internal_to_acronym
from grim.memory import MemoryStore
from grim.types import Grasp, MemoryEntry
from grim_studio.commands.predict import predict

G_MEMORY = pose(Rotation.from_euler("xyz", [0.0, 0.3, 0.5]).as_matrix(), [0.04, 0.02, 0.0])
T_SCENE = pose(Rotation.from_euler("xyz", [0.7, -0.4, 2.0]).as_matrix(), [0.3, -0.2, 0.5])


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, Path]:
    """A real store with two entries (synthetic objects whose features are a fixed function of
    the position, real MiniLM task embeddings), a scene .npz carrying features of the same
    "model", and a candidates file (4x4 stack, the first one on the true scene grasp)."""
    root = tmp_path_factory.mktemp("cli-predict")
    text = minilm()
    store = MemoryStore(root / "memory")
    for eid, seed, task, obj in (
        ("thing-pour", 0, "pour", "thing"),
        ("blob-cut", 3, "cut", "blob"),
    ):
        store.add(
            MemoryEntry(
                id=eid,
                object_name=obj,
                task=task,
                cloud=synthetic_object(seed=seed),
                grasp=Grasp(G_MEMORY, 0.05),
                task_embedding=text.encode([task])[0],
                text_model=text.id,
            )
        )
    scene = synthetic_object(seed=1).transformed(T_SCENE)
    scene_path = root / "scene.npz"
    np.savez(
        scene_path,
        points=scene.points,
        features=scene.features,
        feature_model=np.array(scene.feature_model),
    )
    rng = np.random.default_rng(0)
    truth = T_SCENE @ G_MEMORY
    poses = [truth] + [
        pose(
            truth[:3, :3] @ Rotation.from_rotvec(rng.normal(scale=0.6, size=3)).as_matrix(),
            truth[:3, 3] + rng.normal(scale=0.03, size=3),
        )
        for _ in range(11)
    ]
    cands = root / "cands.npy"
    np.save(cands, np.stack(poses))
    empty = root / "empty-memory"
    MemoryStore(empty)
    return {
        "root": root,
        "memory": root / "memory",
        "scene": scene_path,
        "cands": cands,
        "empty": empty,
    }


def _run(world, *args: str) -> tuple[int, str]:
    """Exit code and stdout (JSON, summary) -- or, on failure, stderr (the error line;
    model-loading progress bars also go to stderr and are dropped here)."""
    base = ["--scene", str(world["scene"]), "--memory", str(world["memory"])]
    res = CliRunner().invoke(predict, [*base, *args])
    if res.exit_code == 0:
        return 0, res.stdout
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith(("Error", "Usage", "Try"))]
    return res.exit_code, "\n".join(lines) if res.exit_code == 1 else res.stderr


def test_predict_writes_the_whole_result_as_json(world):
    out = world["root"] / "result.json"
    code, text = _run(
        world, "--task", "pour water", "--candidates", str(world["cands"]), "--out", str(out)
    )
    assert code == 0, text
    assert "wrote" in text and "thing-pour" in text
    doc = json.loads(out.read_text())
    assert doc["retrieved_id"] == "thing-pour" and doc["grasp_format"] == "internal"
    for key in ("transferred_grasp", "chosen_grasp", "T_scene_from_memory"):
        assert np.asarray(doc[key]).shape == (4, 4)
    # the transferred grasp is the memory grasp carried by the written alignment
    T = np.asarray(doc["T_scene_from_memory"])
    assert np.allclose(doc["transferred_grasp"], T @ G_MEMORY, atol=1e-9)
    dt, da = grasp_error(T, T_SCENE)  # another sampling of the object: a few degrees
    assert dt < 0.003 and da < 3.0
    # ranked candidates with every score, best first; the candidate on the truth wins
    cands = doc["candidates"]
    assert doc["n_candidates"] == len(cands) == 12
    finals = [c["s_final"] for c in cands]
    assert finals == sorted(finals, reverse=True)
    assert sorted(c["index"] for c in cands) == list(range(12))
    assert doc["chosen_from"] == "candidate" and doc["chosen_index"] == 0 == cands[0]["index"]
    assert np.allclose(doc["chosen_grasp"], np.load(world["cands"])[0])
    for c in cands:
        assert c["s_task"] == pytest.approx(c["s_orientation"] + c["s_position"])
        assert c["s_geo"] is None  # a 4x4 file has no quality: w_geo = 0
    assert doc["weights"]["w_geo"] == 0.0
    assert {"embed", "retrieval", "pca", "coarse", "icp", "rerank", "total"} <= set(
        doc["timings_ms"]
    )


def test_without_out_the_json_goes_to_stdout(world):
    code, text = _run(world, "--task", "cut", "--candidates", str(world["cands"]), "--top", "3")
    assert code == 0, text
    doc = json.loads(text)
    assert doc["retrieved_id"] == "blob-cut"
    assert len(doc["candidates"]) == 3 and doc["n_candidates"] == 12


def test_grasps_are_written_in_the_convention_asked_for(world):
    code, text = _run(world, "--task", "pour", "--candidates", str(world["cands"]))
    internal = json.loads(text)
    code, text = _run(
        world,
        "--task",
        "pour",
        "--candidates",
        str(world["cands"]),
        "--candidates-format",
        "internal",
        "--grasp-format",
        "acronym",
    )
    assert code == 0, text
    acr = json.loads(text)
    for key in ("chosen_grasp", "transferred_grasp"):
        assert np.allclose(acr[key], internal_to_acronym(np.asarray(internal[key]))[0])
    assert np.allclose(
        acr["candidates"][0]["pose"],
        internal_to_acronym(np.asarray(internal["candidates"][0]["pose"]))[0],
    )
    code, text = _run(
        world,
        "--task",
        "pour",
        "--candidates",
        str(world["cands"]),
        "--candidates-format",
        "internal",
        "--grasp-format",
        "graspnet",
    )
    gn = json.loads(text)
    assert np.allclose(gn["chosen_grasp"], internal["chosen_grasp"])  # graspnet pose = internal
    row = np.asarray(gn["chosen_grasp_graspnet_row"])
    assert row.shape == (17,)
    assert np.allclose(row[4:13].reshape(3, 3), np.asarray(internal["chosen_grasp"])[:3, :3])


def test_sampled_candidates_and_zero_candidates(world):
    code, text = _run(world, "--task", "pour", "--n-candidates", "30")
    assert code == 0, text
    doc = json.loads(text)
    # at most 30 sampled, then the local candidates around G_S (GrimConfig.local_candidates)
    assert 0 < doc["n_candidates"] and doc["candidates"][0]["s_geo"] is not None
    assert "candidates" in doc["timings_ms"] and "local" in doc["timings_ms"]
    code, text = _run(world, "--task", "pour", "--n-candidates", "0")
    assert code == 0, text
    doc = json.loads(text)
    assert doc["n_candidates"] == 0 and doc["candidates"] == []
    assert doc["chosen_from"] == "transferred"
    assert doc["chosen_grasp"] == doc["transferred_grasp"]
    assert any("no grasp candidates" in n for n in doc["notes"])


def test_paper_rerank_samples_no_local_candidates(world):
    code, text = _run(world, "--task", "pour", "--n-candidates", "30", "--paper-rerank")
    assert code == 0, text
    doc = json.loads(text)
    assert doc["local_candidates"] is False and "local" not in doc["timings_ms"]
    assert 0 < doc["n_candidates"] <= 30  # the sampled ones only
    code, text = _run(world, "--task", "pour", "--n-candidates", "30")
    assert json.loads(text)["local_candidates"] is True


def test_ablation_flags(world):
    code, text = _run(world, "--task", "pour", "--no-refine", "--geometry-only")
    assert code == 0, text
    doc = json.loads(text)
    assert doc["refine"] is False and doc["chosen_from"] == "transferred"
    assert doc["candidates"] == [] and doc["n_candidates"] == 0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--task", "  "], "--task: must not be empty"),
        (
            ["--task", "pour", "--exclude-object", "thing", "--exclude-object", "blob"],
            "nothing left",
        ),
        (["--task", "pour", "--candidates", "/nonexistent/c.npy"], "/nonexistent/c.npy"),
    ],
)
def test_errors_are_one_line_without_a_traceback(world, args, message):
    code, text = _run(world, *args)
    assert code == 1
    assert message in text and "Traceback" not in text
    assert text.startswith("Error: ") and text.count("\n") == 0


def test_a_missing_scene_or_memory_is_named(world, tmp_path):
    res = CliRunner().invoke(
        predict,
        ["--scene", str(tmp_path / "nope.ply"), "--task", "pour", "--memory", str(world["memory"])],
    )
    assert res.exit_code == 1 and "nope.ply" in res.output
    res = CliRunner().invoke(
        predict,
        ["--scene", str(world["scene"]), "--task", "pour", "--memory", str(tmp_path / "nomem")],
    )
    assert res.exit_code == 1 and "nomem" in res.output and not (tmp_path / "nomem").exists()
    res = CliRunner().invoke(
        predict, ["--scene", str(world["scene"]), "--task", "pour", "--memory", str(world["empty"])]
    )
    assert res.exit_code == 1 and "memory is empty" in res.output


def test_an_out_file_in_a_missing_folder_is_refused_and_nothing_is_written(world, tmp_path):
    out = tmp_path / "no" / "such" / "r.json"
    code, text = _run(world, "--task", "pour", "--n-candidates", "0", "--out", str(out))
    assert code == 1 and "does not exist" in text
    assert not out.parent.exists()


def test_an_unknown_grasp_format_is_a_usage_error(world):
    code, text = _run(world, "--task", "pour", "--grasp-format", "ros")
    assert code == 2 and "internal" in text and "acronym" in text


def test_predict_is_wired_into_the_main_cli():
    from grim_studio.cli import main

    assert "predict" in main.list_commands(click.Context(main))
    res = CliRunner().invoke(main, ["predict", "--help"])
    assert res.exit_code == 0 and "--grasp-format" in res.output


# ---- RGB-D frame folders (the operating case) --------------------------------------------------

REALSENSE_K = {"fx": 608.2, "fy": 607.8, "cx": 326.2, "cy": 244.8}
SHIPPED_MEMORY = Path(__file__).resolve().parents[1] / "memory_store"
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "scenes" / "mug_and_bowl"


def _invoke(*args: str) -> tuple[int, str]:
    """Exit code and stdout, or on failure the ``Error`` lines of stderr."""
    res = CliRunner().invoke(predict, list(args))
    if res.exit_code == 0:
        return 0, res.stdout
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith(("Error", "Usage", "Try"))]
    return res.exit_code, "\n".join(lines)


@pytest.fixture()
def intrinsics_json(tmp_path: Path) -> Path:
    path = tmp_path / "realsense_K.json"
    path.write_text(json.dumps(REALSENSE_K))
    return path


def test_a_realsense_folder_is_predicted_from_its_camera(
    world, shared_data: Path, intrinsics_json: Path, tmp_path: Path
):
    """Geometry only (the test memory's features are synthetic): the folder's depth becomes
    the scene, the largest object the target, the stored camera pose the viewpoint."""
    folder = shared_data / "realsense" / "mug_1"
    out = tmp_path / "r.json"
    code, text = _invoke(
        "--scene", str(folder), "--intrinsics", str(intrinsics_json), "--task", "pour",
        "--memory", str(world["memory"]), "--geometry-only", "--alpha", "0",
        "--n-candidates", "40", "--out", str(out),
    )  # fmt: skip
    assert code == 0, text
    doc = json.loads(out.read_text())
    si = doc["scene_input"]
    assert (si["kind"], si["layout"], si["view"]) == ("rgbd_folder", "indexed", 0)
    pose = np.load(folder / "0_camera_pose.npy")
    assert si["viewpoint_from"] == "camera" and np.allclose(si["viewpoint"], pose[:3, 3])
    target = si["target"]
    assert (target["source"], target["rule"], target["pick"]) == ("segmentation", "largest", None)
    assert 5000 < target["n_points"] < 20000 and "largest object" in target["description"]
    # the grasp is on the captured mug (its clean cloud, world frame)
    mug = np.load(folder / "fused_pc_clean.npy")[:, :3]
    dist, _ = cKDTree(mug).query(np.asarray(doc["chosen_grasp"])[:3, 3])
    assert dist < 0.04


def test_a_taskgrasp_view_with_a_pick_and_the_real_models(mug_scan: Path, tmp_path: Path):
    """The shipped memory and its backbone: the view's features are lifted from its image; the
    camera (no pose: the origin) is the viewpoint; --pick chooses the mug."""
    from fixtures import load_script

    rv = load_script("benchmarks/real_views.py").taskgrasp_mug(2)
    T = np.asarray(rv.view.T_world_from_camera)  # camera recovered by registration
    on_mug = (rv.cloud.points - T[:3, 3]) @ T[:3, :3]  # the mug's points in the camera frame
    pick = on_mug[np.argmin(np.linalg.norm(on_mug - on_mug.mean(axis=0), axis=1))]
    out = tmp_path / "r.json"
    code, text = _invoke(
        "--scene", str(mug_scan), "--view", "2", "--pick", ",".join(f"{v:.4f}" for v in pick),
        "--task", "pour", "--memory", str(SHIPPED_MEMORY), "--n-candidates", "40",
        "--out", str(out),
    )  # fmt: skip
    assert code == 0, text
    doc = json.loads(out.read_text())
    si = doc["scene_input"]
    assert si["view"] == 2 and si["viewpoint"] == [0.0, 0.0, 0.0]
    target = si["target"]
    assert target["rule"] == "pick" and target["pick_distance_m"] < 0.005
    assert abs(target["n_points"] - len(rv.cloud)) < 0.15 * len(rv.cloud)
    assert {"select_target", "featurize", "candidates"} <= set(doc["timings_ms"])
    dist, _ = cKDTree(on_mug).query(np.asarray(doc["chosen_grasp"])[:3, 3])
    assert dist < 0.04


def test_a_cloud_file_records_the_viewpoint_given(world):
    code, text = _run(
        world, "--task", "pour", "--n-candidates", "20", "--viewpoint", "0.3,-0.2,1.2"
    )
    assert code == 0, text
    si = json.loads(text)["scene_input"]
    assert si["kind"] == "cloud" and si["viewpoint"] == [0.3, -0.2, 1.2]
    assert si["viewpoint_from"] == "--viewpoint" and si["target"]["source"] == "cloud"
    code, text = _run(world, "--task", "pour", "--n-candidates", "0")
    si = json.loads(text)["scene_input"]
    assert si["viewpoint"] is None and si["viewpoint_from"] is None


def _bad_folder(kind: str, shared: Path, tmp_path: Path) -> Path:
    """A copy of a real folder, spoilt as ``kind`` says."""
    import shutil

    import cv2

    if kind == "mask-selects-nothing":
        dest = tmp_path / "scene"
        shutil.copytree(EXAMPLE, dest)
        cv2.imwrite(str(dest / "mask.png"), np.zeros((480, 640), np.uint8))
        return dest
    src = shared / "realsense" / "mug_1"
    dest = tmp_path / "mug_1"
    dest.mkdir()
    for name in ("0_color.png", "0_depth.npy", "0_camera_pose.npy"):
        shutil.copyfile(src / name, dest / name)
    if kind == "depth-size":
        np.save(dest / "0_depth.npy", np.load(src / "0_depth.npy")[:240, :320])
    return dest


@pytest.mark.parametrize(
    ("kind", "extra", "message"),
    [
        ("no-intrinsics", [], "no camera intrinsics"),
        ("depth-size", ["--intrinsics", "K"], "depth is 320x240 but colour"),
        ("mask-selects-nothing", [], "the target (mask id 1)"),
        ("far-pick", ["--intrinsics", "K", "--pick", "2,2,2"], "the nearest object is"),
        ("far-pick", ["--intrinsics", "K", "--pick", "1,2"], "expected three numbers x,y,z"),
        ("far-pick", ["--intrinsics", "K", "--viewpoint", "0,0,0"], "--viewpoint: an RGB-D"),
        ("far-pick", ["--intrinsics", "K", "--view", "3"], "no view 3 (it has views 0)"),
    ],
)
def test_bad_frame_folders_get_one_error_line_and_nothing_is_written(
    world, shared_data: Path, intrinsics_json: Path, tmp_path: Path, kind, extra, message
):
    folder = _bad_folder(kind, shared_data, tmp_path)
    out = tmp_path / "r.json"
    args = [str(intrinsics_json) if a == "K" else a for a in extra]
    code, text = _invoke(
        "--scene", str(folder), "--task", "pour", "--memory", str(world["memory"]),
        "--geometry-only", "--alpha", "0", "--out", str(out), *args,
    )  # fmt: skip
    assert code == 1 and text.startswith("Error: ") and text.count("\n") == 0, text
    assert message in text and "Traceback" not in text
    assert not out.exists()


def test_folder_options_with_a_cloud_file_are_refused(world, tmp_path: Path):
    out = tmp_path / "r.json"
    for extra in (["--pick", "0,0,0"], ["--view", "1"], ["--intrinsics", "K.npy"]):
        code, text = _run(world, "--task", "pour", "--out", str(out), *extra)
        assert code == 1 and f"{extra[0]}: only for an RGB-D frame folder" in text
    assert not out.exists()
