"""Robot integration: predict a grasp and hand it to a robot as JSON in the robot's base frame.

    python examples/robot_integration.py [--scene DIR] [--task TEXT] [--out grasp.json]

A robot cell knows two transforms from calibration: the camera in the world (here the scene's
``camera_pose.npy``, ``T_world_from_camera``) and the robot base in the same world
(``T_world_from_base``; below, a Franka Emika Panda standing 0.45 m behind the table's front
edge, facing the table). GRIM answers in the frame of the cloud it is given, so the grasp is
mapped with ``T_base_from_world = inv(T_world_from_base)`` and written as:

* ``T_base_from_gripper`` -- GRIM's convention (:mod:`grim.gripper`): origin between the finger
  pads, ``+x`` approach, ``+y`` closing;
* ``T_base_from_hand`` -- the same grasp in the Franka hand / ACRONYM convention (origin at the
  hand flange, ``+z`` approach, ``+x`` closing), via :func:`grim.gripper.internal_to_acronym`;
* position, unit quaternion (x, y, z, w), approach and closing vectors, the opening width, and a
  pre-grasp pose 10 cm back along the approach -- what a motion planner needs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from quickstart import ROOT, SCENES
from scipy.spatial.transform import Rotation

from grim.features import DEFAULT_BACKBONE
from grim.features.backbones import get_backbone
from grim.gripper import internal_to_acronym
from grim.io import load_scene_folder
from grim.memory import MemoryStore
from grim.pipeline import Grim

PREGRASP_DISTANCE = 0.10
"""Metres back along the approach for the pre-grasp pose."""


def franka_base_in_world() -> np.ndarray:
    """``T_world_from_base`` of the example cell: the base on the floor-mounted stand at
    ``(-0.45, 0, 0)`` (the table top height), its ``+x`` pointing across the table."""
    T = np.eye(4)
    T[:3, 3] = [-0.45, 0.0, 0.0]
    return T


def grasp_message(T_base_from_gripper: np.ndarray, width: float, meta: dict) -> dict:
    """The JSON-ready description of one grasp in the robot base frame."""
    R, t = T_base_from_gripper[:3, :3], T_base_from_gripper[:3, 3]
    approach, closing = R[:, 0], R[:, 1]
    pre = T_base_from_gripper.copy()
    pre[:3, 3] = t - PREGRASP_DISTANCE * approach
    hand = internal_to_acronym(T_base_from_gripper)[0]
    return {
        "frame": "robot_base",
        "convention": "grim: origin between the finger pads, +x approach, +y closing, z = x cross y",
        "position": t.round(5).tolist(),
        "quaternion_xyzw": Rotation.from_matrix(R).as_quat().round(6).tolist(),
        "approach": approach.round(6).tolist(),
        "closing": closing.round(6).tolist(),
        "width": round(float(width), 5),
        "T_base_from_gripper": T_base_from_gripper.round(6).tolist(),
        "T_base_from_hand": hand.round(6).tolist(),
        "pregrasp_T_base_from_gripper": pre.round(6).tolist(),
        **meta,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, default=SCENES / "knife_fork_spoon")
    parser.add_argument("--task", default=None, help="task text (default: the scene's first)")
    parser.add_argument("--memory", type=Path, default=ROOT / "memory_store")
    parser.add_argument("--out", type=Path, default=None, help="write the JSON here too")
    args = parser.parse_args()

    scene = load_scene_folder(args.scene)
    task = args.task or scene.tasks[0]
    grim = Grim(MemoryStore(args.memory, create=False), backbone=get_backbone(DEFAULT_BACKBONE))
    pred = grim.predict_frame(scene, task)  # the camera is the sampler's viewpoint

    T_base_from_world = np.linalg.inv(franka_base_in_world())
    T_base_from_gripper = T_base_from_world @ pred.chosen.pose
    message = grasp_message(
        T_base_from_gripper,
        pred.chosen.width,
        {
            "task": task,
            "object": scene.target_object["name"],
            "memory_entry": pred.retrieved_id,
            "chosen_from": pred.chosen_from,
        },
    )
    # one key per line, each value compact: readable, and still plain JSON
    text = "{\n" + ",\n".join(f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in message.items())
    text += "\n}"
    json.loads(text)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
