"""The example scripts run as a user runs them (``python examples/<name>.py``) and do what their
docstrings say. Each loads the real models and the shipped memory, so they are slow."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def _run(script: str, *args: str) -> str:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / script), *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def _is_rigid(T: np.ndarray, atol: float = 1e-4) -> bool:
    R = T[:3, :3]
    return bool(
        np.allclose(R.T @ R, np.eye(3), atol=atol)
        and np.linalg.det(R) > 0
        and np.allclose(T[3], [0, 0, 0, 1])
    )


def test_quickstart_prints_a_grasp_pose() -> None:
    out = _run("quickstart.py")
    assert "retrieved" in out
    rows = out.split("pose (T_world_from_gripper):")[1].strip().splitlines()[:4]
    pose = np.array([[float(v) for v in row.split()] for row in rows])
    assert pose.shape == (4, 4) and _is_rigid(pose, atol=1e-3)  # printed to 4 decimals
    # the grasp is at the mug of the default scene, in the world frame (table at z = 0)
    meta = json.loads((ROOT / "examples/scenes/mug_and_bowl/scene.json").read_text())
    mug = np.asarray(meta["objects"][meta["target"]]["T_world_from_object"])
    assert np.linalg.norm(pose[:3, 3] - mug[:3, 3]) < 0.15
    assert 0.0 < pose[2, 3] < 0.15


def test_robot_integration_writes_the_grasp_in_the_base_frame(tmp_path: Path) -> None:
    out_file = tmp_path / "grasp.json"
    stdout = _run("robot_integration.py", "--out", str(out_file))
    msg = json.loads(out_file.read_text())
    assert json.loads(stdout) == msg
    assert msg["frame"] == "robot_base"
    T = np.asarray(msg["T_base_from_gripper"])
    assert _is_rigid(T)
    assert np.allclose(msg["position"], T[:3, 3], atol=1e-5)
    R = Rotation.from_quat(msg["quaternion_xyzw"]).as_matrix()
    assert np.allclose(R, T[:3, :3], atol=1e-5)
    assert np.allclose(msg["approach"], T[:3, 0], atol=1e-5)
    # pre-grasp: 10 cm back along the approach
    pre = np.asarray(msg["pregrasp_T_base_from_gripper"])
    assert np.allclose(pre[:3, 3], T[:3, 3] - 0.10 * T[:3, 0], atol=1e-5)
    # the hand flange sits 0.1034 m behind the grasp centre along the approach
    hand = np.asarray(msg["T_base_from_hand"])
    assert np.allclose(hand[:3, 3], T[:3, 3] - 0.1034 * T[:3, 0], atol=1e-4)
    # mapped back into the world (the base stands at x = -0.45), it is at the scene's knife
    meta = json.loads((ROOT / "examples/scenes/knife_fork_spoon/scene.json").read_text())
    knife = np.asarray(meta["objects"][meta["target"]]["T_world_from_object"])
    world = T[:3, 3] + np.array([-0.45, 0.0, 0.0])
    assert np.linalg.norm(world[:2] - knife[:2, 3]) < 0.15


def test_add_demonstration_stores_an_entry_that_the_next_query_retrieves() -> None:
    shipped = sorted(p.name for p in (ROOT / "memory_store" / "entries").iterdir())
    out = _run("add_demonstration.py")
    lines = {line.split()[0]: line for line in out.splitlines() if line.strip()}
    assert "pitcher" not in lines["before"].split("retrieved")[1].split()[0]
    added = lines["added"].split("'")[1]
    assert added.startswith("pitcher-")
    assert f"retrieved '{added}'" in lines["after"]
    # the shipped memory was not touched
    assert sorted(p.name for p in (ROOT / "memory_store" / "entries").iterdir()) == shipped
