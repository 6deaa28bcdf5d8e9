"""Teach GRIM from code: add a demonstration to a memory, then use it in a query.

    python examples/add_demonstration.py [--memory DIR]

The default memory has no pitcher. Asked to ``pour`` with the pitcher of the example scene
``pitcher_and_mug``, GRIM retrieves some other object's entry. This script

1. copies the shipped memory to a working folder (the shipped one is never modified; pass
   ``--memory`` to write into a store of your own instead),
2. asks GRIM for a ``pour`` grasp on the pitcher (before),
3. makes a demonstration the way the studio's *Teach* panel does: a point on the handle, the
   gripper approaching along the inward surface normal there
   (:func:`grim.candidates.estimate_normals`), closing across the handle, opened to the
   handle's width plus a margin,
4. stores it as a new :class:`~grim.types.MemoryEntry` (source ``expert_demo``) with
   :meth:`grim.memory.MemoryStore.add`,
5. asks again (after): the new entry is retrieved and its grasp transferred.

Where is "the handle"? In the studio you click it. Here the example scene knows the pitcher's
pose and :mod:`grim.parts` knows its parts, so the script picks the handle's points that way --
the one step that stands in for the click.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import numpy as np
from quickstart import ROOT, SCENES

from grim.candidates import estimate_normals
from grim.features import DEFAULT_BACKBONE, DEFAULT_TEXT_ENCODER
from grim.features.backbones import get_backbone
from grim.features.lifting import featurize_cloud
from grim.features.text import get_text_encoder
from grim.gripper import DEFAULT_GRIPPER
from grim.io import SceneFrame, load_scene_folder
from grim.memory import MemoryStore
from grim.parts import part_of_point
from grim.pipeline import Grim, Prediction
from grim.retrieve import entry_task_embedding
from grim.types import FeatureCloud, Grasp, MemoryEntry

TASK = "pour"
OBJECT = "pitcher"
SCENE = "pitcher_and_mug"
MARGIN = 0.008
"""Opening beyond the handle's width on each side (metres)."""


def part_in_object(scene: SceneFrame, points_world: np.ndarray) -> np.ndarray:
    """Part labels of world-frame points of the scene's target (its pose is in scene.json)."""
    obj = scene.target_object
    T_object_from_world = np.linalg.inv(np.asarray(obj["T_world_from_object"]))
    pts = points_world @ T_object_from_world[:3, :3].T + T_object_from_world[:3, 3]
    return part_of_point(obj["key"], pts)


def demonstrate(scene: SceneFrame, cloud: FeatureCloud, part: str) -> Grasp:
    """A grasp on ``part`` of the scene object, built as the studio's demonstration panel does:
    a surface point, the inward normal as approach, closing across the part, a fitting width."""
    pts = cloud.points.astype(np.float64)
    on_part = part_in_object(scene, pts) == part
    part_pts = pts[on_part]
    # the clicked point: the part's point nearest its middle
    middle = part_pts.mean(axis=0)
    p = part_pts[np.argmin(np.linalg.norm(part_pts - middle, axis=1))]
    # approach along the inward normal, the normal turned to face the camera first
    normals = estimate_normals(pts)
    n = normals[np.flatnonzero(on_part)[np.argmin(np.linalg.norm(part_pts - middle, axis=1))]]
    eye = scene.viewpoint
    if n @ (eye - p) < 0:
        n = -n
    approach = -n
    # closing across the part: orthogonal to the approach and to the part's long axis
    flat = part_pts - part_pts.mean(axis=0)
    flat -= np.outer(flat @ approach, approach)
    long_axis = np.linalg.svd(flat, full_matrices=False)[2][0]
    closing = np.cross(approach, long_axis)
    closing /= np.linalg.norm(closing)
    # the grasp centre half the part's thickness below the surface, mid-way across it
    across = (part_pts - p) @ closing
    near = np.abs((part_pts - p) @ long_axis) < DEFAULT_GRIPPER.finger_breadth / 2
    lo, hi = np.percentile(across[near], [1, 99])
    depth = 0.5 * np.ptp((part_pts[near] - p) @ approach)
    centre = p + depth * approach + 0.5 * (lo + hi) * closing
    width = min(float(hi - lo) + 2 * MARGIN, DEFAULT_GRIPPER.max_width)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = approach, closing, np.cross(approach, closing)
    pose[:3, 3] = centre
    return Grasp(pose, width)


def report(label: str, scene: SceneFrame, pred: Prediction) -> None:
    transferred = part_in_object(scene, pred.transferred.pose[None, :3, 3])[0]
    chosen = part_in_object(scene, pred.chosen.pose[None, :3, 3])[0]
    print(
        f"{label:7s} retrieved {pred.retrieved_id!r} ({pred.entry.task!r} on a "
        f"{pred.entry.object_name}); its grasp transferred to the {OBJECT} lands on the "
        f"{transferred}; the chosen {pred.chosen_from} grasp on the {chosen}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--memory", type=Path, default=None, help="store to write into")
    args = parser.parse_args()

    workdir = None
    if args.memory is None:
        workdir = Path(tempfile.mkdtemp(prefix="grim-demo-"))
        args.memory = workdir / "memory_store"
        shutil.copytree(ROOT / "memory_store", args.memory, ignore=shutil.ignore_patterns(".lock"))
    try:
        store = MemoryStore(args.memory, create=True)
        scene = load_scene_folder(SCENES / SCENE)
        backbone = get_backbone(DEFAULT_BACKBONE)
        text_encoder = get_text_encoder(DEFAULT_TEXT_ENCODER)
        cloud = featurize_cloud(scene.target, backbone, views=[scene.view])
        grim = Grim(store, backbone=backbone, text_encoder=text_encoder)

        report("before", scene, grim.predict(cloud, TASK, viewpoint=scene.viewpoint))

        grasp = demonstrate(scene, cloud, "handle")
        entry = MemoryEntry(
            id=store.new_id(OBJECT),
            object_name=OBJECT,
            task=TASK,
            cloud=cloud.with_normals(estimate_normals(cloud.points)),
            grasp=grasp,
            source="expert_demo",
            provenance=(
                f"{TASK} with a {OBJECT} held by its handle; added by examples/add_demonstration.py"
            ),
            task_embedding=entry_task_embedding(TASK, OBJECT, text_encoder),
            text_model=text_encoder.id,
        )
        store.add(entry)
        print(f"added   {entry.id!r} to {args.memory} ({len(store)} entries)")

        report("after", scene, grim.predict(cloud, TASK, viewpoint=scene.viewpoint))
    finally:
        if workdir is not None:
            shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    main()
