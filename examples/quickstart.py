"""Quickstart: load the shipped memory, predict a task-oriented grasp on an example scene.

    python examples/quickstart.py [--scene examples/scenes/mug_and_bowl] [--task drink]

Steps (one library call each): read the scene folder, one RGB-D frame
(:func:`grim.io.load_scene_folder`), and ask GRIM for a grasp on it
(:meth:`grim.pipeline.Grim.predict_frame`): the target object is cut out with the scene's
instance mask, its image features are lifted from the same frame, and the camera is the
viewpoint of the candidate sampler. The grasp is printed in the scene's world frame (``z`` up,
the table at ``z = 0``) in GRIM's gripper convention (:mod:`grim.gripper`: origin between the
finger pads, ``+x`` approach, ``+y`` closing).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from grim.features import DEFAULT_BACKBONE
from grim.features.backbones import get_backbone
from grim.io import load_scene_folder
from grim.memory import MemoryStore
from grim.pipeline import Grim

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "examples" / "scenes"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, default=SCENES / "mug_and_bowl")
    parser.add_argument("--task", default=None, help="task text (default: the scene's first)")
    parser.add_argument("--memory", type=Path, default=ROOT / "memory_store")
    args = parser.parse_args()

    scene = load_scene_folder(args.scene)
    task = args.task or scene.tasks[0]
    store = MemoryStore(args.memory, create=False)
    backbone = get_backbone(DEFAULT_BACKBONE)  # the backbone the shipped memory was built with
    grim = Grim(store, backbone=backbone)
    # the target from the mask, features from the frame it was seen in, the camera as viewpoint
    pred = grim.predict_frame(scene, task)

    grasp = pred.chosen
    R, t = grasp.pose[:3, :3], grasp.pose[:3, 3]
    hit = pred.retrieval.best
    print(f"scene   {scene.name}: {scene.description}")
    print(f"object  {scene.target_object['name']} ({len(pred.scene)} points from the depth frame)")
    print(f"task    {task!r}")
    print(
        f"memory  {len(store)} entries; retrieved {pred.retrieved_id!r} ({pred.entry.task!r} on a {pred.entry.object_name}), similarity {hit.joint:.3f} (visual {hit.visual:.3f}, task {hit.task_score:.3f})"
    )
    print(f"grasp   ({pred.chosen_from}) in the world frame, gripper convention of grim.gripper:")
    print(f"  centre   [{t[0]:+.4f}, {t[1]:+.4f}, {t[2]:+.4f}] m")
    print(f"  approach [{R[0, 0]:+.3f}, {R[1, 0]:+.3f}, {R[2, 0]:+.3f}]")
    print(f"  closing  [{R[0, 1]:+.3f}, {R[1, 1]:+.3f}, {R[2, 1]:+.3f}]")
    print(f"  width    {grasp.width * 1000:.1f} mm")
    print("  pose (T_world_from_gripper):")
    for row in grasp.pose:
        print("    " + "  ".join(f"{v:+.4f}" for v in row))
    print(f"time    {pred.timings_ms['total'] / 1000:.1f} s")


if __name__ == "__main__":
    main()
